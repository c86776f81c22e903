"""A simulated AO loop with lag, WFS noise and pseudo-open-loop reconstruction (paper §5).

Sign conventions are DESIGN.md's: the DM applies ``u_applied(t) = (1−f)·u(t−i) + f·u(t−i−1)``
(``i = floor(lag)``, ``f = lag − i``, ``u(t−k)`` the command computed at frame t−k), the true
residual is ``r(t) = φ(t) − u_applied(t)``, the WFS measures ``s(t) = r(t) + n(t)``, and the
controller sees the POL frame ``w(t) = s(t) + u_applied(t)`` rebuilt by the C++
:class:`~aopredict.PolReconstructor`. The zonal case of §5: interaction and control matrices
are the identity, all values in nm of optical path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..filter import Filter
from ..realtime import PolReconstructor, Predictor


class OpenLoopIntegrator:
    """The paper's baseline: the unity-gain open-loop integrator, ``u(t) = w(t)``.

    It applies the last POL measurement; in the bright-star regime it is the optimal
    non-predictive controller (§5.1).
    """

    def reset(self, m: int) -> None:
        pass

    def command(self, pol: np.ndarray, residual: np.ndarray) -> np.ndarray:
        return pol


class LeakyIntegrator:
    """Classic closed-loop integrator ``u(t) = (1 − leak)·u(t−1) + gain·s(t)``."""

    def __init__(self, gain: float = 0.5, leak: float = 0.0):
        if not (0 < gain <= 2 and 0 <= leak < 1):
            raise ValueError(f"need 0 < gain <= 2 and 0 <= leak < 1, got {gain}, {leak}")
        self.gain, self.leak = gain, leak

    def reset(self, m: int) -> None:
        self._u = np.zeros(m, dtype=np.float32)

    def command(self, pol: np.ndarray, residual: np.ndarray) -> np.ndarray:
        self._u = (1.0 - self.leak) * self._u + self.gain * residual
        return self._u


class PredictiveController:
    """The EOF predictive controller: ``u(t) = ŵ(t + lag)`` from the C++ :class:`Predictor`."""

    def __init__(self, filt: Filter):
        self.filter = filt
        self.predictor = Predictor(filt)

    def reset(self, m: int) -> None:
        if m != self.predictor.m_out:
            raise ValueError(f"filter predicts {self.predictor.m_out} values, the loop has {m}")
        self.predictor.reset()

    def command(self, pol: np.ndarray, residual: np.ndarray) -> np.ndarray:
        return self.predictor.push(pol)


@dataclass
class LoopRun:
    """What a loop run records, one row per frame (nm).

    Attributes
    ----------
    residual : (T, m) true residual ``φ − u_applied`` (only a simulation knows it)
    pol : (T, m) POL frames seen by the controller
    command : (T, m) commands ``u(t)`` sent at each frame (the probe included)
    measurement : (T, m) or None
        WFS measurements ``s(t) = g·r(t) + n(t)`` (:meth:`AOLoop.run`; None from
        :meth:`AOLoop.run_batch`)
    """

    residual: np.ndarray
    pol: np.ndarray
    command: np.ndarray
    measurement: np.ndarray | None = None

    def rms_nm(self, start: int = 0) -> float:
        """RMS residual over frames ``start:`` and elements (piston included), in nm."""
        return float(np.sqrt(np.mean(self.residual[start:].astype(np.float64) ** 2)))


class AOLoop:
    """A zonal closed loop driven frame by frame through the C++ POL reconstructor.

    Parameters
    ----------
    lag : float
        Loop delay in frames (≥ 1): the command computed at frame t is applied at t + lag.
    noise_nm : float
        RMS of the white WFS noise per element and frame, in nm (1.51 nm in §5.1).
    seed : int
        Seed of the noise.
    pol_delay : float, optional
        Delay [frames] the POL reconstruction assumes (≥ 1); default ``lag`` (exact POL).
        A different value is the delay error of :mod:`aopredict.stability`.
    optical_gain : float
        The WFS's true gain (> 0): it measures ``g·r(t) + n(t)`` while POL assumes 1.
    """

    def __init__(self, lag: float = 2.0, noise_nm: float = 0.0, seed: int = 0,
                 pol_delay: float | None = None, optical_gain: float = 1.0):
        if not (np.isfinite(lag) and lag >= 1):
            raise ValueError(f"lag must be ≥ 1 frame, got {lag}")
        pol_delay = lag if pol_delay is None else pol_delay
        if not (np.isfinite(pol_delay) and pol_delay >= 1):
            raise ValueError(f"pol_delay must be ≥ 1 frame, got {pol_delay}")
        if not (np.isfinite(optical_gain) and optical_gain > 0):
            raise ValueError(f"optical_gain must be > 0, got {optical_gain}")
        self.lag, self.noise_nm, self.seed = float(lag), float(noise_nm), seed
        self.pol_delay, self.optical_gain = float(pol_delay), float(optical_gain)

    @property
    def exact_pol(self) -> bool:
        """True when the POL model matches the loop (no delay or gain error)."""
        return self.pol_delay == self.lag and self.optical_gain == 1.0

    def noise(self, shape) -> np.ndarray:
        """The WFS noise sequence of this loop (the same for every controller)."""
        rng = np.random.default_rng(self.seed)
        return (self.noise_nm * rng.standard_normal(shape)).astype(np.float32)

    def run(self, phase_nm: np.ndarray, controller, probe_nm: np.ndarray | None = None) -> LoopRun:
        """Close the loop on an open-loop phase sequence (T, m) in nm.

        ``probe_nm`` (T, m), if given, is added to the controller's command at each frame (the
        identification probe of :func:`aopredict.identify`): the DM and the POL reconstruction
        see the sum, the controller does not."""
        phase = np.asarray(phase_nm, dtype=np.float32)
        n_frames, m = phase.shape
        if probe_nm is not None:
            probe_nm = np.asarray(probe_nm, dtype=np.float32)
            if probe_nm.shape != phase.shape:
                raise ValueError(f"probe shape {probe_nm.shape} differs from the phase's "
                                 f"{phase.shape}")
        noise = self.noise(phase.shape)
        pol_rec = PolReconstructor(m, self.pol_delay)
        gain = np.float32(self.optical_gain)
        controller.reset(m)
        i = int(np.floor(self.lag))
        f = np.float32(self.lag - i)
        depth = i + 2
        history = np.zeros((depth, m), dtype=np.float32)  # history[k] = u(t-1-k) at frame t
        residual = np.empty_like(phase)
        pol = np.empty_like(phase)
        command = np.empty_like(phase)
        measured = np.empty_like(phase)
        for t in range(n_frames):
            applied = (1 - f) * history[i - 1] + f * history[i] if f else history[i - 1]
            residual[t] = phase[t] - applied
            measured[t] = gain * residual[t] + noise[t]
            pol[t] = pol_rec.push(measured[t], history[0])
            command[t] = controller.command(pol[t], measured[t])
            if probe_nm is not None:
                command[t] += probe_nm[t]
            history[1:] = history[:-1]
            history[0] = command[t]
        return LoopRun(residual, pol, command, measured)

    def run_batch(self, phase_nm: np.ndarray, filt: Filter) -> LoopRun:
        """The predictive loop as one C++ pass over the whole sequence (offline evaluation).

        With exact POL reconstruction the controller sees ``w = φ + n`` whatever it did
        before, so the commands are the predictor's outputs on ``φ + n``; the tests show this
        equals :meth:`run` with a :class:`PredictiveController`. Refused with a model error
        (:attr:`exact_pol` false), where that no longer holds.
        """
        if not self.exact_pol:
            raise ValueError("run_batch needs exact POL (pol_delay = lag, optical_gain = 1); "
                             "use run()")
        phase = np.asarray(phase_nm, dtype=np.float32)
        pol = phase + self.noise(phase.shape)
        command = Predictor(filt).run(pol)
        return LoopRun(phase - self.applied(command), pol, command)

    def applied(self, command: np.ndarray) -> np.ndarray:
        """``u_applied(t)`` for each frame from the commands ``u(t)`` computed at each frame."""
        i = int(np.floor(self.lag))
        f = np.float32(self.lag - i)
        out = np.zeros_like(command)
        out[i:] = (1 - f) * command[: len(command) - i]
        if f:
            out[i + 1 :] += f * command[: len(command) - i - 1]
        return out
