"""How the monitor turns a stream of states into windowed spectra: one table for the node and ``lyap bag``.

The live ``monitor`` node declares these fields as ROS parameters of the
same names; ``lyap bag`` offers them as ``--window``, ``--hop``, ... options.
Both build a `MonitorSettings`, which validates itself.
"""
from __future__ import annotations

import dataclasses

from lyap_monitor import choices
from lyap_monitor.settings import check, setting
from lyap_monitor.systems.base import ParameterError


@dataclasses.dataclass(frozen=True)
class MonitorSettings:
    """Window, stream checks and Jacobian backend of the estimator (all read-only in the node)."""

    window: int = setting(1000, "window length", unit="steps", lower=2, upper=10_000_000)
    hop: int = setting(100, "states per estimator update and publication", unit="steps",
                       lower=1, upper=1_000_000)
    transient: int = setting(200, "states ignored at the start and after every restart", unit="steps",
                             lower=0, upper=10_000_000)
    max_gap_periods: float = setting(1.5, "largest stamp advance accepted without a restart",
                                     unit="periods dt", lower=1.01, upper=1e6)
    backend: str = setting("auto", "Jacobian backend (fd: MuJoCo C finite differences; mjx: jitted "
                           "jacfwd of the MJX step; auto: fd for MuJoCo robots on a CPU, else mjx)",
                           choices=choices.JACOBIAN_BACKEND_CHOICES)
    fd_differences: str = setting("centred", "finite differences of the fd backend "
                                  "(forward: about half the cost, less accurate)",
                                  choices=choices.FD_DIFFERENCES)
    max_threads: int = setting(1, "most CPU threads the Jacobians of a block run on (the fd backend's "
                               "MuJoCo C threads; message intake comes on top)", lower=1, upper=64)
    fd_threads: int = setting(0, "deprecated name of max_threads (0: not given); if given, it sets "
                              "max_threads", lower=0, upper=64)
    method: str = setting("qr", "qr: Lyapunov exponents; svd: the paper's per-step estimator "
                          "(only the sum is meaningful)", choices=choices.METHODS)

    sample_fraction: float = setting(1.0, "largest share of each block's states whose Jacobians are "
                                     "computed (below 1: L_lambda from a stratified random subsample, "
                                     "no spectrum; the node also lowers it to meet max_latency_s)",
                                     lower=0.0, upper=1.0)
    seed: int = setting(0, "seed of the subsample draws (the same seed draws the same states live and "
                        "in lyap bag)", lower=0, upper=2**31 - 1)

    def __post_init__(self):
        check(self)
        if self.fd_threads:
            if self.max_threads not in (MonitorSettings.max_threads, self.fd_threads):
                raise ParameterError(f"fd_threads {self.fd_threads} (the deprecated name of max_threads) "
                                     f"disagrees with max_threads {self.max_threads}; give max_threads only")
            object.__setattr__(self, "max_threads", self.fd_threads)
        if self.hop > self.window:
            raise ParameterError(f"hop {self.hop} must not exceed window {self.window}")
