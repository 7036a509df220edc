"""scripts/sensitivity_kink.py: its comparison of two runs' per-step discrete choices (the
closed-loop runs themselves are the script's, minutes of MJX compile)."""

import numpy as np
import pytest


def test_switch_steps_compares_neighbour_sets_as_sets_and_flags_elementwise(load_script):
    m = load_script("sensitivity_kink")
    a = np.array([[3, 1, 2], [4, 5, 6], [7, 8, 9]])
    b = np.array([[1, 2, 3], [4, 5, 0], [9, 8, 7]])  # step 0 and 2 the same sets reordered, step 1 one swapped
    assert m.switch_steps(a, b) == [1]
    assert m.switch_steps(np.array([0, 1, 1, 0]), np.array([0, 1, 0, 0])) == [2]
    assert m.switch_steps(a, a) == []
    with pytest.raises(ValueError, match="different shapes"):
        m.switch_steps(a, a[:2])


def test_bad_options_exit_2(load_script, capsys):
    m = load_script("sensitivity_kink")
    for argv in (["--n", "1"], ["--step", "0"], ["--param", "colour"]):
        with pytest.raises(SystemExit) as e:
            m.main(argv)
        assert e.value.code == 2
    capsys.readouterr()
