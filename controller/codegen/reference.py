"""The Python side of the C entry point ``tsc_step``, built from the project's own pieces.

``PythonStep.step(frames)`` = ``Codec.decode_state`` -> ``MpcController.command`` ->
``SafetyModel.check`` (forces quantised by the codec's round trip, DBC-range clipped as the
daemon's wire does) or ``SafetyModel.passive_command`` when the MPC fell back ->
``Codec.encode_command``. The generated C must produce the same bytes (tests/controller/
test_codegen.py). The mode is the daemon's decision rule (controller/daemon/decision.py
``decide``): ACTIVE when accepted, FALLBACK_SOLVER_FAILURE for a solver fallback or a
non-finite answer, FALLBACK_SAFETY_REJECT otherwise; a cycle that fails decoding is a content
fault (FALLBACK_BAD_INPUT) and a repeated state counter a sequence fault
(FALLBACK_STALE_INPUT), both with zero forces (no velocity is known to apply the passive law
at) and the last good state's sequence number (the MPC is not run for them).
"""

from __future__ import annotations

import numpy as np

from controller.codegen.export import default_safety_limits
from controller.daemon import watchdog as W
from controller.daemon.decision import CycleInputs, Outcome, decide
from controller.daemon.safety import SafetyLimits, SafetyModel
from controller.mpc.controller import MpcController
from dbc import database as dbm
from dbc.codec import Codec, CommandMode, DamperCommand, FrameError


def _mode(inputs: CycleInputs) -> CommandMode:
    """The command mode the daemon's decision gives (every cycle here sends one), as the DBC's
    mode (the daemon's wire enum has the same values)."""
    mode = decide(inputs).mode
    assert mode is not None
    return CommandMode(int(mode))


class PythonStep:
    """Reference for tsc_step on one MpcController (the controller's state is advanced)."""

    def __init__(self, ctrl: MpcController, codec: Codec | None = None,
                 limits: SafetyLimits | None = None) -> None:
        self.ctrl = ctrl
        self.codec = codec or Codec()
        self.limits = limits or default_safety_limits(ctrl, self.codec)
        lay = self.codec.layouts[dbm.COMMAND_MESSAGE]
        i = lay.index("force_fl")
        self._f_lo, self._f_hi = float(lay.lo[i]), float(lay.hi[i])
        self.safety = SafetyModel(ctrl.region, self.limits, quantize=self.quantize)
        self.k = 0
        self._last_seq = 0
        self._have_state = False

    def quantize(self, u: np.ndarray) -> np.ndarray:
        """(4,) N: the forces clipped to the DBC range and quantised as the wire does."""
        f = np.clip(np.asarray(u, dtype=float), self._f_lo, self._f_hi)
        return self.codec.quantize_command(DamperCommand(seq=0, forces=f)).forces

    def reset(self) -> None:
        """Start over: controller, safety rate reference, cycle count and sequence."""
        self.ctrl.reset()
        self.safety.reset()
        self.k = 0
        self._last_seq = 0
        self._have_state = False

    def step(self, messages) -> tuple[bytes, int]:
        """messages: the five TruckState can.Messages of one cycle -> (command bytes, mode)."""
        t = self.k * self.limits.cycle_time
        try:
            frame = self.codec.decode_state(list(messages))
            stale = self._have_state and int(frame.seq) == self._last_seq
        except FrameError:
            frame, stale = None, False
        if frame is None or stale:
            kind = W.REPEATED if stale else W.OUT_OF_RANGE
            mode = _mode(CycleInputs(W.Mode.DEGRADED, (kind,)))
            forces = self.quantize(np.zeros(4))
            self.safety.record(forces, t)
            seq = self._last_seq
        else:
            self._have_state = True
            meas = frame.to_measurement()
            v = meas.x[11:15]
            fb0 = self.ctrl.stats.fallbacks
            u = self.ctrl.command(meas)
            if self.ctrl.stats.fallbacks > fb0:
                verdict = self.safety.passive_command(v, t)
                inputs = CycleInputs(W.Mode.ACTIVE, outcome=Outcome.ERROR)
            else:
                verdict = self.safety.check(u, v, t, True)
                inputs = CycleInputs(W.Mode.ACTIVE, outcome=Outcome.FORCES,
                                     accepted=verdict.accepted,
                                     reject_reason=verdict.reasons[0] if verdict.reasons else "")
            mode = _mode(inputs)
            forces = verdict.forces
            seq = self._last_seq = int(frame.seq)
        msg = self.codec.encode_command(DamperCommand(seq=seq, forces=forces, mode=mode),
                                        counter=self.k % 15)
        self.k += 1
        return bytes(msg.data), int(mode)
