"""Companion FMUs for closed-loop co-simulation: a discrete controller and a seeded disturbance.

``Controller.fmu`` is a sampled PD law on the TM's phi and x, the way electrostatic actuation holds
a test mass: at every sample it reads phi, x and the injection inputs and sets

    tau_z = sat( -(kp_phi phi_k + kd_phi (phi_k - phi_{k-1}) / Ts) + inj_tau_z, tau_max )
    F_x   = sat( -(kp_x   x_k   + kd_x   (x_k   - x_{k-1})   / Ts) + inj_F_x,   F_max )

held until the next sample (Ts = ``sample_period``). In a co-simulation its output reaches the
plant at the next communication point, one step after the sample (see README).

``Disturbance.fmu`` produces ``tau_z`` and ``F_x`` disturbances: an injection sine
(amplitude, frequency) plus white noise of a given standard deviation, drawn per sample period from
a counter-based generator keyed by (``seed``, sample index), so a run repeats exactly whatever
the host's step pattern.
"""
from __future__ import annotations

import math

import numpy as np
from pythonfmu import DefaultExperiment, Fmi2Causality, Fmi2Variability, Integer, Real

from .fmu import RejectingSlave
from .parameters import Param, ParameterError

_C = "controller default"
CONTROLLER_PARAMS = (
    Param("kp_phi", 3.7e-7, "N.m/rad", 0.0, 1.0, "proportional gain of the torsion loop", _C),
    Param("kd_phi", 5.2e-6, "N.m.s/rad", 0.0, 1.0, "derivative gain of the torsion loop", _C),
    Param("kp_x", 0.5, "N/m", 0.0, 1e4, "proportional gain of the x loop", _C),
    Param("kd_x", 0.2, "N.s/m", 0.0, 1e3, "derivative gain of the x loop", _C),
    Param("sample_period", 0.04, "s", 0.0, 10.0, "controller sample period Ts", _C, lower_open=True),
    Param("tau_max", 1e-6, "N.m", 0.0, 1.0, "actuator saturation of tau_z", _C, lower_open=True),
    Param("F_max", 1e-4, "N", 0.0, 10.0, "actuator saturation of F_x", _C, lower_open=True),
)
_D = "disturbance default"
DISTURBANCE_PARAMS = (
    Param("sine_tau_z", 0.0, "N.m", 0.0, 1.0, "amplitude of the injection sine on tau_z", _D),
    Param("sine_F_x", 0.0, "N", 0.0, 10.0, "amplitude of the injection sine on F_x", _D),
    Param("sine_frequency", 0.01, "Hz", 0.0, 1e3, "frequency of the injection sines", _D),
    Param("noise_tau_z", 0.0, "N.m", 0.0, 1.0, "standard deviation of the white torque noise", _D),
    Param("noise_F_x", 0.0, "N", 0.0, 10.0, "standard deviation of the white force noise", _D),
    Param("sample_period", 0.04, "s", 0.0, 10.0, "period at which a new noise sample is drawn", _D,
          lower_open=True),
)


def saturate(u: float, limit: float) -> float:
    """Clip u to [-limit, limit] (the actuator's range)."""
    return max(-limit, min(limit, u))


def pd_step(y: float, y_prev: float, kp: float, kd: float, ts: float) -> float:
    """The sampled PD law -(kp y_k + kd (y_k - y_{k-1}) / Ts)."""
    return -(kp * y + kd * (y - y_prev) / ts)


def noise_sample(seed: int, index: int, channel: int) -> float:
    """Standard normal sample number ``index`` of ``channel``, reproducible for a ``seed``."""
    return float(np.random.default_rng([int(seed) & 0xFFFFFFFF, int(index), int(channel)]).standard_normal())


def disturbance_value(p: dict, seed: int, t: float) -> tuple[float, float]:
    """(tau_z, F_x) of the disturbance at time t [s]: sine + noise held over its sample period."""
    k = int(math.floor(t / p["sample_period"] + 1e-9))
    s = math.sin(2 * math.pi * p["sine_frequency"] * t)
    return (p["sine_tau_z"] * s + p["noise_tau_z"] * noise_sample(seed, k, 0),
            p["sine_F_x"] * s + p["noise_F_x"] * noise_sample(seed, k, 1))


class _Companion(RejectingSlave):
    PARAMS: tuple = ()
    author = "peterfmu developers"
    license = "MIT"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        from . import __version__
        self.version = __version__
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=1000.0, step_size=0.04)
        for p in self.PARAMS:
            setattr(self, p.name, p.default)
            self.register_variable(Real(p.name, causality=Fmi2Causality.parameter,
                                        variability=Fmi2Variability.fixed, description=p.description))
        self.register_error_flag()
        self._ready = False
        self._p = None

    def exit_initialization_mode(self):
        self.peterfmu_error = False
        p = self._params()
        if p is None:
            return
        self._p = p
        self._start()
        self._ready = True

    def _start(self):
        """Set the initial state from the validated parameters ``self._p``."""

    def _get_fmu_state(self):
        state = super()._get_fmu_state()
        state.update(_ready=self._ready, _p=self._p)
        return state

    def _set_fmu_state(self, state):
        state = dict(state)
        self._ready = state.pop("_ready")
        self._p = state.pop("_p")
        super()._set_fmu_state(state)

    def _params(self) -> dict | None:
        values = {}
        try:
            for p in self.PARAMS:
                p.check(getattr(self, p.name))
                values[p.name] = float(getattr(self, p.name))
        except ParameterError as err:
            self._reject(str(err))
            return None
        return values

    def _check_step(self, step_size):
        self.peterfmu_error = False
        if not self._ready:
            return self._reject("do_step called before a successful initialization")
        if not (step_size >= 0 and math.isfinite(step_size)):
            return self._reject(f"communication step size = {step_size!r} s: allowed a finite step >= 0")
        return True


class ControllerSlave(_Companion):
    """Sampled PD controller on phi and x with actuator saturation and additive injection inputs."""

    PARAMS = CONTROLLER_PARAMS
    description = "peterfmu discrete PD controller on phi and x (electrostatic-actuation style)"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.phi = self.x = self.inj_tau_z = self.inj_F_x = 0.0
        self.tau_z = self.F_x = 0.0
        for name, what in (("phi", "measured TM torsion [rad]"), ("x", "measured TM x [m]"),
                           ("inj_tau_z", "torque added to the command [N m] (injection)"),
                           ("inj_F_x", "force added to the command [N] (injection)")):
            self.register_variable(Real(name, causality=Fmi2Causality.input, variability=Fmi2Variability.continuous,
                                        description=what, start=0.0))
        for name, what in (("tau_z", "torque command on the TM [N m]"), ("F_x", "force command on the TM [N]")):
            self.register_variable(Real(name, causality=Fmi2Causality.output,
                                        variability=Fmi2Variability.discrete, description=what))
        self._prev = None
        self._k = 0

    def _start(self):
        self._prev = None  # the first sample has no previous one: its derivative term is 0
        self._k = 0

    def do_step(self, current_time, step_size):
        if not self._check_step(step_size):
            return False
        if not all(math.isfinite(v) for v in (self.phi, self.x, self.inj_tau_z, self.inj_F_x)):
            return self._reject(f"non-finite input at t = {current_time} s: phi = {self.phi!r}, x = {self.x!r}, "
                                f"inj_tau_z = {self.inj_tau_z!r}, inj_F_x = {self.inj_F_x!r}")
        p = self._p
        ts = p["sample_period"]
        # sample k is due at k Ts: a counter, not a running sum of Ts (whose round-off drifts by
        # more than any tolerance over a long run and skips a sample)
        if current_time >= self._k * ts - 1e-6 * ts:
            if self._prev is None:
                self._prev = (self.phi, self.x)
            tau = pd_step(self.phi, self._prev[0], p["kp_phi"], p["kd_phi"], ts) + self.inj_tau_z
            force = pd_step(self.x, self._prev[1], p["kp_x"], p["kd_x"], ts) + self.inj_F_x
            self.tau_z = saturate(tau, p["tau_max"])
            self.F_x = saturate(force, p["F_max"])
            self._prev = (self.phi, self.x)
            self._k += 1
        return True

    def _get_fmu_state(self):
        state = super()._get_fmu_state()
        state.update(_prev=None if self._prev is None else list(self._prev), _k=self._k)
        return state

    def _set_fmu_state(self, state):
        state = dict(state)
        prev = state.pop("_prev")
        self._prev = None if prev is None else tuple(prev)
        self._k = state.pop("_k")
        super()._set_fmu_state(state)


class DisturbanceSlave(_Companion):
    """Seeded, reproducible torque and force disturbances: injection sine plus white noise."""

    PARAMS = DISTURBANCE_PARAMS
    description = "peterfmu disturbance source: injection sine and seeded white noise on tau_z and F_x"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.seed = 1
        self.register_variable(Integer("seed", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                                       description="seed of the noise generator (same seed, same run)"))
        self.tau_z = self.F_x = 0.0
        for name, what in (("tau_z", "disturbance torque [N m]"), ("F_x", "disturbance force [N]")):
            self.register_variable(Real(name, causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                                        description=what))

    def _start(self):
        self.tau_z, self.F_x = disturbance_value(self._p, self.seed, 0.0)

    def do_step(self, current_time, step_size):
        if not self._check_step(step_size):
            return False
        self.tau_z, self.F_x = disturbance_value(self._p, self.seed, current_time + step_size)
        return True
