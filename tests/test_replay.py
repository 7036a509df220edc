"""Replay of recorded runs through the estimator (cupjax.experiments.replay, cupjax replay).

Independent references: a geometrically constructed tilt (hand poses built from a known
object rotation about the pivot and a known cup deformation, wrenches from a linear cup
law), synthetic ROS 1 bags written with rosbags' writer (known mm → m conversions and
quaternion order), and the paper's own recorded estimate on the real hardware logs.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import spatial as sp
from cupjax.core import system as S
from cupjax.core.task import box_task, load_task_file
from cupjax.experiments import replay as R

N_STEPS = 15
L_MM = 124.0


# ---------------------------------------------------------------------------------------
# a synthetic tilt with a known truth (no simulator)

def _task(mass=1e-5):
    # the wooden cube of the paper (m): cup at x = 23.04 mm on the top face, pivot at +x
    return box_task(mass, (0.0384, 0.0384, 0.0384), (0.02304, 0.0, 0.0384), gripper_length=L_MM * 1e-3)


def _truth(task, cup, X_of_t, rate_deg=1.0, n=N_STEPS):
    """Object tilting about the pivot edge; hand placed so that the deformation is X_of_t(t)."""
    h = np.asarray(task.half_sizes)
    pivot = np.array([h[0], 0.0, 0.0])
    g0 = task.initial_object_pose()
    th = np.radians(rate_deg) * np.arange(n)
    hp, hq, W, op, oq = [], [], [], [], []
    for t, a in enumerate(th):
        Ry = np.asarray(sp.so3_exp(jnp.array([0.0, a, 0.0])))
        g_o = sp.Pose(jnp.asarray(Ry), jnp.asarray(pivot + Ry @ (np.asarray(g0.p) - pivot)))
        X = jnp.asarray(X_of_t(t))
        g_C = sp.pose_compose(S.contact_frame(task, g_o), sp.pose_inverse(sp.deformation_pose(X)))
        g_h = sp.pose_compose(g_C, sp.Pose(jnp.eye(3), jnp.array([0.0, 0.0, -float(task.gripper_length)])))
        p, q = sp.pose_to_quat(g_h)
        hp.append(np.asarray(p)), hq.append(np.asarray(q)), W.append(np.asarray(cup.wrench(X)))
        po, qo = sp.pose_to_quat(g_o)
        op.append(np.asarray(po)), oq.append(np.asarray(qo))
    return np.array(hp), np.array(hq), np.array(W), np.array(op), np.array(oq), th


def _run(hp, hq, W, op, oq, point="lip"):
    n = len(hp)
    return R.HardwareRun("synthetic", "memory", "bag", np.arange(n) * 0.5, hp, hq, W, point, op, oq, {})


class _TF:  # the parts of a TaskFile that replay_run uses
    def __init__(self, task):
        self.task = task


def test_energy_replay_recovers_a_consistent_tilt():
    """W = 0 at the rest deformation and a massless block: the energy QP's minimiser is the
    deformation the cup model reads off the wrench, so the replay must track the truth."""
    task = _task()
    cup = S.LinearCup.default()
    X_rest = np.asarray(cup.local_fit(jnp.zeros(6))[1])
    hp, hq, W, op, oq, th = _truth(task, cup, lambda t: X_rest)
    s = R.replay_run(_TF(task), cup, _run(hp, hq, W, op, oq), estimator="energy", per_step=True)
    assert s["qp_failures"] == 0
    assert s["start_offset_mm"] == pytest.approx([0, 0, 0], abs=1e-6)
    assert abs(s["estimated_final_angle_deg"] - np.degrees(th[-1])) < 0.3
    assert s["max_abs_difference_deg"] < 0.3
    est = np.array(s["per_step"]["estimated_angle_deg"])
    assert est[0] == 0.0 and np.all(np.diff(est) > 0.5)


def test_fit_replay_tracks_a_bending_cup():
    """The fit QP matches the model's deformation: a cup bending back by 0.3°/step (θ_y < 0 in C,
    whose y axis is the world's −y) and compressing more each step (wrench from the linear law)
    still gives the true tilt."""
    task = _task(0.108)
    cup = S.LinearCup.default()
    X_rest = np.asarray(cup.local_fit(jnp.zeros(6))[1])

    def X(t):
        return X_rest + np.array([0.0, 0.0, -2e-4 * t, 0.0, -np.radians(0.3) * t, 0.0])

    hp, hq, W, op, oq, th = _truth(task, cup, X)
    s = R.replay_run(_TF(task), cup, _run(hp, hq, W, op, oq), estimator="fit")
    assert s["qp_failures"] == 0
    assert s["max_abs_difference_deg"] < 0.3
    # and the hand rotated less than the object by the cup's bending
    assert s["hand_rotation_final_deg"] == pytest.approx(np.degrees(th[-1]) - 0.3 * (N_STEPS - 1), abs=0.05)


def test_flange_wrench_is_moved_to_the_lip():
    task = _task()
    cup = S.LinearCup.default()
    W = np.random.default_rng(0).normal(size=(4, 6))
    w_flange = np.asarray(S.cup_to_flange_wrench(task, jnp.asarray(W)))
    run = R.HardwareRun("x", "m", "runlog", np.arange(4.0), None, None, w_flange, "flange", None, None, {})
    np.testing.assert_allclose(R.cup_wrench(task, run), W, atol=1e-12)
    np.testing.assert_allclose(R.cup_wrench(task, run._replace(wrench=W, wrench_point="lip"), -1.0), -W)
    with pytest.raises(ValueError, match="wrench_point"):
        R.cup_wrench(task, run._replace(wrench_point="sensor"))
    assert cup is not None


def test_start_offset_recovers_an_injected_tool_offset():
    task = _task()
    cup = S.LinearCup.default()
    X_rest = np.asarray(cup.local_fit(jnp.zeros(6))[1])
    hp, hq, W, *_ = _truth(task, cup, lambda t: X_rest, n=2)
    delta = np.array([0.002, -0.001, 0.015])  # the recorded point sits δ before the true flange
    Rh = np.asarray(sp.quat_to_matrix(jnp.asarray(hq[0])))
    d = R.start_offset(task, cup, hp[0] - Rh @ delta, hq[0], W[0])
    np.testing.assert_allclose(d, delta, atol=1e-9)


def test_runlog_replay(tmp_path):
    """A cupjax.runlog/1 file (flange wrench, m) replays like the in-memory run."""
    from cupjax.hw.log import RunLog

    task = _task()
    cup = S.LinearCup.default()
    X_rest = np.asarray(cup.local_fit(jnp.zeros(6))[1])
    hp, hq, W, op, oq, th = _truth(task, cup, lambda t: X_rest)
    log = RunLog(8)
    for i in range(N_STEPS + 1):
        r = log.row()
        if i == 0:
            continue  # a first row without feedback (NaN pose) must be skipped
        j = i - 1
        log.set(r, cycle=i, t=0.01 * i, robot_p=hp[j], robot_q=hq[j],
                wrench=np.asarray(S.cup_to_flange_wrench(task, jnp.asarray(W[j]))))
    path = log.save(tmp_path / "run.npz", rate_hz=100.0, fault_names=["f"], state_names=list("abcd"), meta={})
    run = R.load_log_run(path)
    assert run.steps == N_STEPS and run.wrench_point == "flange" and run.paper_p is None
    s = R.replay_run(_TF(task), cup, run, estimator="energy")
    assert s["paper_final_angle_deg"] is None
    assert abs(s["estimated_final_angle_deg"] - np.degrees(th[-1])) < 0.3
    # a log in mm is refused
    d = dict(np.load(path))
    d["robot_p"] = d["robot_p"] * 1e3
    np.savez(tmp_path / "mm.npz", **d)
    with pytest.raises(ValueError, match="looks like mm"):
        R.load_log_run(tmp_path / "mm.npz")


# ---------------------------------------------------------------------------------------
# synthetic ROS 1 bags

ORIGIN_MM = np.array([49.22, 400.22, 262.2])


def _task_json(tmp_path, drop=None):
    d = {"object_mass": 0.108, "object_lx": 38.4, "object_ly": 38.4, "object_lz": 38.4, "fric_coef": 1,
         "finger_contact_position": [[23.04], [0], [38.4]],
         "finger_contact_rotm": [[1, 0, 0], [0, -1, 0], [0, 0, -1]], "gripper_length": 124,
         "env_contact1": [[38.4], [38.4], [-38.4]], "env_contact2": [[38.4], [-38.4], [-38.4]],
         "origin": ORIGIN_MM.reshape(3, 1).tolist(),
         "object_trajectory": [[0, 1]] * 3 + [[1, 1], [0, 0], [0, 0], [0, 0]],
         "actual_start": [[72.26], [400.22], [472], [0], [1], [0], [0]]}
    if drop:
        d.pop(drop)
    p = tmp_path / f"task{'_no_' + drop if drop else ''}.json"
    p.write_text(json.dumps(d))
    return p


def _write_bag(path, n=5, *, topics=("wrench", "robot position", "object position"), pos_scale=1.0,
               torque_scale=1.0):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Hd, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Pt, Qt, Po = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Pose"]
    V3, Wr = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Wrench"]
    PS, WS = T["geometry_msgs/msg/PoseStamped"], T["geometry_msgs/msg/WrenchStamped"]
    rows = []
    with Writer(path) as w:
        conns = {}
        for tp in topics:
            conns[tp] = w.add_connection(tp, (WS if tp == "wrench" else PS).__msgtype__, typestore=ts)
        for i in range(n):
            t_ns = 1_558_906_835_000_000_000 + i * 700_000_000
            a = np.radians(i)
            rp = np.array([72.26 + i, 400.22, 472.0 - 0.5 * i]) * pos_scale  # mm
            # flange down, then turning about +y: ROS order x, y, z, w
            qh = np.asarray(sp.matrix_to_quat(sp.so3_exp(jnp.array([0.0, a, 0.0])) @ jnp.diag(jnp.array([1.0, -1, -1]))))
            op = np.array([38.4 - 38.4 * np.cos(a) + 38.4 * np.sin(a), 0, 38.4 * np.cos(a) + 38.4 * np.sin(a)])
            op = op * pos_scale
            qo = np.array([np.cos(a / 2), 0, np.sin(a / 2), 0])
            f = np.array([-0.5, 0.3, -4.0 - 0.1 * i])
            tq = np.array([10.0, -5.0 * i, 3.0]) * torque_scale  # N·mm
            rows.append((rp, qh, op, qo, f, tq))
            for tp in topics:
                hdr = Hd(seq=i, stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9 + (0 if tp == "wrench" else 5_000_000)),
                         frame_id="contact_frame" if tp == "wrench" else "world")
                if tp == "wrench":
                    msg = WS(header=hdr, wrench=Wr(force=V3(x=f[0], y=f[1], z=f[2]), torque=V3(x=tq[0], y=tq[1], z=tq[2])))
                else:
                    p, q = (rp, qh) if tp == "robot position" else (op, qo)
                    msg = PS(header=hdr, pose=Po(position=Pt(x=p[0], y=p[1], z=p[2]),
                                                 orientation=Qt(x=q[1], y=q[2], z=q[3], w=q[0])))
                w.write(conns[tp], t_ns, ts.serialize_ros1(msg, msg.__msgtype__))
    return rows


def test_bag_loader_units_and_frames(tmp_path):
    rows = _write_bag(tmp_path / "run.bag")
    tf = load_task_file(_task_json(tmp_path))
    run = R.load_bag_run(tmp_path / "run.bag", tf)
    assert run.has_pose and run.steps == 5 and run.wrench_point == "lip"
    rp, qh, op, qo, f, tq = map(np.array, zip(*rows))
    np.testing.assert_allclose(run.hand_p, (rp - ORIGIN_MM) * 1e-3, atol=1e-12)
    np.testing.assert_allclose(run.hand_q, qh, atol=1e-12)  # w-first after the reorder
    np.testing.assert_allclose(run.paper_p, op * 1e-3, atol=1e-12)
    np.testing.assert_allclose(run.wrench, np.c_[f, tq * 1e-3], atol=1e-12)
    np.testing.assert_allclose(run.t, np.arange(5) * 0.7, atol=1e-6)
    assert run.meta["wrench_frame_id"] == "contact_frame"
    assert run.meta["max_stamp_gap_robot_wrench_s"] == pytest.approx(0.005, abs=1e-6)
    assert run.meta["start_minus_actual_start_mm"] == pytest.approx([0, 0, 0], abs=1e-9)
    # the paper's tilt read back about the pivot axis: 1°/step
    np.testing.assert_allclose(np.degrees(R.paper_tilt(tf.task, run)), np.arange(5), atol=1e-9)


def test_open_loop_bag_reports_wrench_only(tmp_path):
    _write_bag(tmp_path / "ol.bag", topics=("wrench",))
    tf = load_task_file(_task_json(tmp_path))
    run = R.load_bag_run(tmp_path / "ol.bag", tf)
    assert not run.has_pose
    s = R.replay_run(tf, None, run, per_step=True)
    assert s["estimated_final_angle_deg"] is None and s["paper_final_angle_deg"] is None
    assert "no robot or object pose" in s["note"]
    assert len(s["per_step"]["wrench"]) == 5 and s["wrench_summary"]["peak_force_N"] > 4.0


@pytest.mark.parametrize("topics,missing", [
    (("robot position", "object position"), "'wrench'"),
    (("wrench", "robot position"), "'object position'"),
    (("wrench", "object position"), "'robot position'"),
])
def test_bag_missing_topics_refused(tmp_path, topics, missing):
    _write_bag(tmp_path / "b.bag", topics=topics)
    tf = load_task_file(_task_json(tmp_path))
    with pytest.raises(ValueError, match=missing):
        R.load_bag_run(tmp_path / "b.bag", tf)


def test_bag_in_metres_refused(tmp_path):
    _write_bag(tmp_path / "m.bag", pos_scale=1e-3)
    tf = load_task_file(_task_json(tmp_path))
    with pytest.raises(ValueError, match="looks like metres"):
        R.load_bag_run(tmp_path / "m.bag", tf)


def test_bag_torques_in_newton_metres_refused(tmp_path):
    _write_bag(tmp_path / "t.bag", torque_scale=1e-3)
    tf = load_task_file(_task_json(tmp_path))
    with pytest.raises(ValueError, match="looks like N·m"):
        R.load_bag_run(tmp_path / "t.bag", tf)


def test_cli_refuses_bad_input(tmp_path, capsys):
    from cupjax.cli import main

    _write_bag(tmp_path / "ol.bag", topics=("wrench",))
    bad = _task_json(tmp_path, drop="origin")
    assert main(["replay", "--task", str(bad), "--bag", str(tmp_path / "ol.bag")]) == 2
    assert "missing key(s) ['origin']" in capsys.readouterr().err
    good = _task_json(tmp_path)
    assert main(["replay", "--task", str(good)]) == 2
    assert "exactly one of --bag" in capsys.readouterr().err
    _write_bag(tmp_path / "nw.bag", topics=("robot position", "object position"))
    assert main(["replay", "--task", str(good), "--bag", str(tmp_path / "nw.bag")]) == 2
    assert "no 'wrench' topic" in capsys.readouterr().err
    assert main(["replay", "--task", str(good), "--bag", str(tmp_path / "ol.bag"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pose_available"] is False and out["steps"] == 5


def test_unreadable_bags_refused_in_one_line(tmp_path, capsys):
    """A truncated, an empty and a foreign file given as a bag: a ValueError naming the file
    from the loader, and from the CLI one line on stderr and exit code 2 (no traceback)."""
    from cupjax.cli import main

    _write_bag(tmp_path / "good.bag", n=20)
    raw = (tmp_path / "good.bag").read_bytes()
    (tmp_path / "truncated.bag").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "empty.bag").write_bytes(b"")
    good_task = _task_json(tmp_path)
    (tmp_path / "foreign.bag").write_text(good_task.read_text())  # a JSON file with a .bag name
    tf = load_task_file(good_task)
    assert R.load_bag_run(tmp_path / "good.bag", tf).steps == 20
    for name in ("truncated", "empty", "foreign"):
        bag = tmp_path / f"{name}.bag"
        with pytest.raises(ValueError, match="not a readable ROS 1 bag") as ei:
            R.load_bag_run(bag, tf)
        assert str(bag) in str(ei.value) and "\n" not in str(ei.value)
        assert main(["replay", "--task", str(good_task), "--bag", str(bag)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(bag) in err and "Traceback" not in err


def test_observer_replay_of_a_consistent_tilt():
    """The controller's online estimator (QP + height observer) on a run whose cup model is exact:
    the measured contact point is where the estimate puts it, so β̂ stays at zero and the tilt is
    the truth; the paper-lag comparison and the step jumps are reported."""
    task = _task()
    cup = S.LinearCup.default()
    X_rest = np.asarray(cup.local_fit(jnp.zeros(6))[1])
    hp, hq, W, op, oq, th = _truth(task, cup, lambda t: X_rest)
    s = R.replay_run(_TF(task), cup, _run(hp, hq, W, op, oq), estimator="energy", observe=True)
    assert s["observer"] and s["qp_failures"] == 0
    assert abs(s["estimated_final_angle_deg"] - np.degrees(th[-1])) < 0.3
    assert np.max(np.abs(s["height_estimate_mm"])) < 0.05
    assert s["max_step_jump_deg"] == pytest.approx(1.0, abs=0.3)
    # ours at t − 1 against a log one step ahead of the truth differs by one step (1°)
    assert s["max_abs_difference_lagged_deg"] == pytest.approx(1.0, abs=0.3)


# ---------------------------------------------------------------------------------------
# the paper's hardware logs

def test_hardware_heavy_run_matches_the_papers_estimate(hardware_dir, tmp_path, capsys):
    """The metal block (heavy_2): our energy estimator, fed the recorded poses and wrenches
    with the real calibration, stays within a few degrees of the paper's own estimate."""
    from cupjax.cli import main

    png = tmp_path / "h2.png"
    rc = main(["replay", "--task", str(hardware_dir / "tasks" / "task_heavy.json"),
               "--bag", str(hardware_dir / "runs" / "heavy_2.bag"), "--json", "--per-step", "--plot", str(png)])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["steps"] == 60 and s["qp_failures"] == 0 and png.stat().st_size > 10_000
    ps = s["per_step"]
    assert ps["paper_angle_deg"][0] == pytest.approx(0.0, abs=1e-6)
    assert 55 < s["paper_final_angle_deg"] < 60
    assert abs(s["estimated_final_angle_deg"] - s["paper_final_angle_deg"]) < 4.0
    assert s["max_abs_difference_deg"] < 5.0
    # the recorded flange starts within 5 mm of the task's actual_start
    assert np.max(np.abs(s["meta"]["start_minus_actual_start_mm"])) < 5.0
    # the estimated cup deformation stays in the calibrated range (|bend| < 35°, compressed)
    X = np.array(ps["X_mm_deg"])
    assert np.all(np.linalg.norm(X[:, 3:5], axis=1) < 35.0) and np.all(X[:, 2] < 0)


def test_hardware_open_loop_bag(hardware_dir):
    tf = load_task_file(hardware_dir / "tasks" / "task_openloop.json")
    run = R.load_bag_run(hardware_dir / "runs" / "openloop_0mm_1558820442.bag", tf)
    assert not run.has_pose and run.steps == 51
    assert run.meta["wrench_frame_id"] == "contact_frame"


def _replay_group(hardware_dir, names, task_of, **kw):
    from cupjax.cli.replay import load_cup

    cup = load_cup(hardware_dir / "calibration" / "cup_calibration.json", 20)
    out = []
    for n in names:
        tf = load_task_file(hardware_dir / "tasks" / task_of(n))
        out.append(R.replay_run(tf, cup, R.load_bag_run(hardware_dir / "runs" / f"{n}.bag", tf), **kw))
    return out


HEAVY = [f"heavy_{i}" for i in range(1, 12)]
CONTACT = [f"normal_contact{i}" for i in range(1, 7)]


@pytest.mark.hardware_data
def test_hardware_observer_replay_heavy(hardware_dir):
    """The online estimator (QP + height observer) on the metal block: no QP failure, the paper's
    logged estimate is below the measured truth (the paper's own finding), and β̂ stays inside the
    observer's clip (10 mm)."""
    (s,) = _replay_group(hardware_dir, ["heavy_2"], lambda n: "task_heavy.json", observe=True)
    assert s["qp_failures"] == 0 and s["observer"]
    assert s["paper_final_angle_deg"] < 62.19 - 2.11
    assert np.all(np.abs(s["height_estimate_mm"]) <= 10.0 + 1e-9)
    assert s["max_abs_difference_lagged_deg"] < 8.0


@pytest.mark.hardware_data
@pytest.mark.xfail(strict=True, reason="issue 17 goal not reached: the heavy runs end at 57.85 ± 2.14° "
                   "(57.67 ± 1.99° with the observer; the paper measured 62.19°), the tilt pinned by the cup "
                   "model's rigid torsion row; see docs/replay.md § Against the measured angles")
@pytest.mark.parametrize("observe", [False, True], ids=["energy", "energy+observer"])
def test_hardware_goal_against_the_measured_angles(hardware_dir, observe):
    """Issue 17's goal, one set of defaults for every run: the 11 metal-block runs end within 1.5° of
    the measured 62.19° (sd ≤ 2.5°), no step jumps by more than 3°, every step within 8° of the
    paper's logged estimate; the wooden cube's six contact runs agree within 3°."""
    heavy = _replay_group(hardware_dir, HEAVY, lambda n: "task_heavy.json", observe=observe)
    fin = np.array([s["estimated_final_angle_deg"] for s in heavy])
    assert abs(fin.mean() - 62.19) <= 1.5 and fin.std(ddof=1) <= 2.5
    assert max(s["max_step_jump_deg"] for s in heavy) <= 3.0
    assert max(s["max_abs_difference_lagged_deg"] for s in heavy) <= 8.0
    contact = _replay_group(hardware_dir, CONTACT, lambda n: f"task_{n}.json", observe=observe)
    cf = np.array([s["estimated_final_angle_deg"] for s in contact])
    assert cf.max() - cf.min() <= 3.0


def test_replay_cup_model_takes_the_stiffness_source():
    """`cupjax replay --stiffness-from` and `scripts/replay_all.py --stiffness-from` reach the model."""
    from cupjax.cli.replay import load_cup
    from cupjax.paths import shipped_dataset

    assert load_cup(shipped_dataset(), 20).stiffness_from == "wrench"
    assert load_cup(shipped_dataset(), 20, "deformation").stiffness_from == "deformation"


def test_hardware_pivot_friction_and_the_sliding_translation_channel(hardware_dir, load_script):
    """docs/replay.md § "Against the measured angles", 7.: the table force that holds the metal
    block, from the recorded wrench alone, asks for a friction ratio near 0.45 early in the tilt
    and far less at the end; a pivot free to slide along +x lowers the translation channel but
    leaves it above the measured 62.19°."""
    from cupjax.core.cup import LocalLinearCup
    from cupjax.io.datasets import read_paper_json

    diag, replay_all = load_script("replay_diagnosis"), load_script("replay_all")
    cup = LocalLinearCup.fit(read_paper_json(hardware_dir / "calibration" / "cup_calibration.json"), k=20)
    (r,) = diag.friction_rows(hardware_dir, cup, replay_all.task_for, ["heavy_2"])
    assert 0.35 < r["ratio_early_median"] <= r["ratio_max"] < 0.6
    assert r["ratio_last"] < 0.5 * r["ratio_early_median"]
    assert r["slide_mm"] > 0.0
    assert 62.19 < r["translation_sliding_deg"] < r["translation_sticking_deg"]
