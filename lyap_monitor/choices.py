"""The names users choose from (estimator methods, Jacobian and loss backends, difference schemes).

They live here, importable without JAX or MuJoCo, because the ``lyap`` command's
parser, the settings tables and the launch file need them before any numerical
module is loaded; `lyap_monitor.lyapunov`, `lyap_monitor.jacobians` and
`lyap_monitor.mujoco_loss` re-export them under the same names.
"""

METHODS = ("qr", "svd")  # lyapunov: QR (Benettin) exponents, or the paper's per-step SVD
JACOBIAN_BACKENDS = ("mjx", "fd")  # jacobians.BACKENDS
JACOBIAN_BACKEND_CHOICES = ("auto", *JACOBIAN_BACKENDS)  # what users may ask for; "auto" resolves
# Finite differences of the "fd" backend.  Forward costs about half of centred
# and is less accurate per Jacobian, while windowed sums barely differ:
# docs/bench_monitor_rate.md, "finite differences".
FD_DIFFERENCES = ("centred", "forward")
LOSS_BACKENDS = ("auto", "mjx", "mujoco")  # mujoco_loss.BACKENDS
GRADIENT_DIFFERENCES = ("central", "forward")  # finite-difference gradients in u: 2K + 1 or K + 1 losses
