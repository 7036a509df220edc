"""The controller's modes and fault logic (``docs/estimation_control.md`` §Faults).

* good step → :attr:`Mode.RUN`: the control QP's command, which becomes the last safe one;
* not good → :attr:`Mode.HOLD`: the last safe command again, for at most ``max_hold``
  consecutive cycles; then :attr:`Mode.STOP` (latched; the command is not valid);
* vacuum lost → :attr:`Mode.BACKOFF` (latched): retreat ``backoff`` (m) along the cup axis
  from the hand pose at the moment of the loss.

Its state is :class:`ModeState` (``modes_init`` / ``modes_update``).
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax.numpy as jnp
from jax.typing import ArrayLike

from cupjax.core import spatial as sp
from cupjax.core.spatial import Pose

__all__ = ["Mode", "MODE_NAMES", "RUN", "HOLD", "STOP", "BACKOFF", "ModeState", "modes_init", "modes_update"]


class Mode(enum.IntEnum):
    """``Command.mode``: what the step's command is."""

    RUN = 0  #: the control QP's command
    HOLD = 1  #: the last safe command (a bad step, at most ``max_hold`` in a row)
    STOP = 2  #: latched stop (``Command.valid`` false)
    BACKOFF = 3  #: latched retreat after a vacuum loss


RUN, HOLD, STOP, BACKOFF = Mode.RUN, Mode.HOLD, Mode.STOP, Mode.BACKOFF
MODE_NAMES = {m.value: m.name for m in Mode}


class ModeState(NamedTuple):
    """``hold``: consecutive bad cycles; ``mode``: the last mode (STOP / BACKOFF latch);
    ``safe_p`` (3,) m, ``safe_q`` (4,) w-first: the last safe command; ``backoff_p``,
    ``backoff_q``: the back-off target (set on vacuum loss)."""

    hold: jnp.ndarray
    mode: jnp.ndarray
    safe_p: jnp.ndarray
    safe_q: jnp.ndarray
    backoff_p: jnp.ndarray
    backoff_q: jnp.ndarray


def modes_init(p: ArrayLike, q: ArrayLike) -> ModeState:
    """RUN, no bad cycles, the hand pose ``(p, q)`` as the safe and back-off command."""
    return ModeState(hold=jnp.asarray(0), mode=jnp.asarray(RUN), safe_p=p, safe_q=q, backoff_p=p, backoff_q=q)


def modes_update(ms: ModeState, good: ArrayLike, sealed: ArrayLike, g_h: Pose, cmd_p: ArrayLike, cmd_q: ArrayLike,
                 max_hold: ArrayLike, backoff: ArrayLike
                 ) -> tuple[ModeState, jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """One cycle of the fault logic.  ``good``: the step's verdict; ``sealed``: the vacuum;
    ``g_h``: the hand pose; ``(cmd_p, cmd_q)``: the step's command; ``max_hold`` (cycles),
    ``backoff`` (m).  Returns ``(new state, out_p, out_q, mode, run, latched)``."""
    hold = jnp.where(good, 0, ms.hold + 1)
    mode = jnp.where(good, RUN, jnp.where(hold <= max_hold, HOLD, STOP))
    mode = jnp.where(sealed, mode, BACKOFF)
    latched = (ms.mode == STOP) | (ms.mode == BACKOFF)
    mode = jnp.where(latched, ms.mode, mode)
    # back-off target, fixed at the first BACKOFF step: retreat along −z of C (away from the object)
    first_backoff = (mode == BACKOFF) & (ms.mode != BACKOFF)
    retreat = g_h.p - backoff * g_h.R[:, 2]
    backoff_p = jnp.where(first_backoff, retreat, ms.backoff_p)
    backoff_q = jnp.where(first_backoff, sp.matrix_to_quat(g_h.R), ms.backoff_q)
    run = mode == RUN
    out_p = jnp.where(run, cmd_p, jnp.where(mode == BACKOFF, backoff_p, ms.safe_p))
    out_q = jnp.where(run, cmd_q, jnp.where(mode == BACKOFF, backoff_q, ms.safe_q))
    new = ModeState(hold=hold, mode=mode.astype(ms.mode.dtype), safe_p=jnp.where(run, cmd_p, ms.safe_p),
                    safe_q=jnp.where(run, cmd_q, ms.safe_q), backoff_p=backoff_p, backoff_q=backoff_q)
    return new, out_p, out_q, mode, run, latched
