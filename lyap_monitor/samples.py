"""The monitor's receiving pipeline, without ROS: message fields -> blocks of states.

`SampleStream` turns the fields of ``sensor_msgs/JointState`` (and, for a
floating base, ``nav_msgs/Odometry`` with the *identical* stamp) into full
robot states ``x (state_dim,)`` and hands them out ``hop`` at a time as a
`Block`.  The live monitor node and the offline ``lyap bag`` tool feed the
same class, so they accept, reject and restart on exactly the same samples
and report the same counters.

Messages arrive as fields (`add_joint_state`, `add_odometry`), as message
objects (rclpy's or rosbags') or as serialized CDR payloads (a raw
subscription, a bag record: `add_joint_state_cdr`, `add_odometry_cdr`, decoded
by `lyap_monitor.cdr`); all go through the same checks below.

Rules (each rejection / restart is counted by reason, see `counters`):

* A JointState is **rejected** (its state never enters a block) for
  ``malformed`` (a payload that does not decode: truncated, another
  encoding), ``empty`` (no names, positions or velocities), ``names`` (not exactly the
  robot's joints: missing, extra or repeated; reordered names are accepted;
  names the layout ignores are dropped), ``no_velocity``, ``no_effort`` (the
  robot recovers held actuator setpoints from efforts and the message has
  none), ``length`` (position/velocity arrays not one per name) or
  ``non_finite`` (NaN/inf).  An Odometry payload that does not decode is
  counted as ``odom_malformed``; a decoded one is rejected with its JointState
  for ``non_finite`` or ``quaternion`` (norm off by > 1e-3).  A JointState (or Odometry) that is
  still unmatched when ``pending`` newer ones are waiting is dropped and
  counted as ``unmatched`` (``odom_unmatched``); a floating-base state never
  enters a block without its base.
* The stamp of each accepted state is checked against the previous one
  (``dt`` s expected): a stamp that goes **backwards** or **repeats**, or
  advances by more than ``max_gap_periods · dt`` (``stamp_gap``) or by less
  than ``dt / 2`` (``stamp_early``), **restarts** the window: the partial
  block is discarded, the generation number is incremented (the estimator
  starts afresh) and the next ``transient`` states are skipped.  Gaps of up
  to ``max_gap_periods`` periods are bridged (the missing steps' Jacobians
  are simply absent from the product).
* `restart` may also be called by the consumer (``backlog``).

The per-sample path allocates nothing but the handed-out block (one
``(hop, state_dim)`` array per hop, and once per run the transient states it
carries as ``Block.lead`` for the controller-state observer) and caches the
name permutation of every distinct name order.

`feed` is the estimator step both consumers apply to each block: the robot's
Jacobians (`lyap_monitor.jacobians`) of all its states into
`lyapunov.stream_update`, or of the stratified subsample `subsample` draws
into L_λ's estimate alone (docs/monitor.md#a-latency-budget-instead-of-a-backlog).
"""
from __future__ import annotations

import collections
from typing import NamedTuple, Sequence

import numpy as np

from lyap_monitor import cdr, lyapunov, message_fields

JOINT_REJECT_REASONS = ("malformed", "empty", "names", "no_velocity", "no_effort", "length", "non_finite", "unmatched")
REJECT_REASONS = JOINT_REJECT_REASONS + ("quaternion",)  # an Odometry: non_finite or quaternion
RESTART_REASONS = ("stamp_backwards", "stamp_repeat", "stamp_gap", "stamp_early", "backlog")
DEFAULT_PENDING = 64


class Block(NamedTuple):
    """``hop`` consecutive accepted states.

    Attributes:
      generation: restarts before this block (blocks of one generation form
        one continuous run; the estimator restarts when it changes).
      states: ``(hop, state_dim)`` states, oldest first.
      stamps: ``(hop,)`` stamps in integer nanoseconds.
      first_ns: stamp of the generation's first state (before its transient) [ns];
        an offline replay starting there reproduces the run's estimates exactly.
      lead: ``(k, state_dim)`` the generation's transient states before this block, oldest first
        (only in its first block, else ``k = 0``): the controller-state observer steps over
        them (`lyap_monitor.controller_observer`).
    """

    generation: int
    states: np.ndarray
    stamps: np.ndarray
    first_ns: int
    lead: np.ndarray = np.empty((0, 0))


class SampleStream:
    """Decode, check and block robot states; see the module docstring.

    Args:
      layout: the robot's `message_fields.MessageLayout`.
      dt: expected seconds between consecutive states (the system step).
      hop: states per `Block`.
      transient: states skipped at the start and after every restart.
      max_gap_periods: largest accepted stamp advance, in periods ``dt``
        (> 1; the default 1.5 tolerates no lost message).
      pending: unmatched JointState / Odometry halves kept, each (floating base).
    """

    def __init__(self, layout: message_fields.MessageLayout, *, dt: float, hop: int, transient: int = 0,
                 max_gap_periods: float = 1.5, pending: int = DEFAULT_PENDING):
        if not (dt > 0 and hop >= 1 and transient >= 0 and max_gap_periods > 1 and pending >= 1):
            raise ValueError(f"need dt > 0, hop >= 1, transient >= 0, max_gap_periods > 1, pending >= 1; "
                             f"got dt={dt}, hop={hop}, transient={transient}, "
                             f"max_gap_periods={max_gap_periods}, pending={pending}")
        self.layout = layout
        self._floating = layout.floating_base
        self.hop, self.transient = int(hop), int(transient)
        self._dt_ns = dt * message_fields.NS_PER_S
        self._max_step_ns = max_gap_periods * dt * message_fields.NS_PER_S
        self._pending_max = int(pending)
        self._decoder = message_fields.JointStateDecoder(layout)
        self._cdr = cdr.JointStateReader()
        self._scratch = (np.zeros(layout.state_dim) if layout.template is None
                         else np.array(layout.template, dtype=np.float64))
        self._block = np.empty((self.hop, layout.state_dim))
        self._lead = np.empty((self.transient, layout.state_dim))  # the transient states (controller observer)
        self._lead_fill = 0
        self._stamps = np.empty(self.hop, dtype=np.int64)
        self._fill = 0
        self._skip = self.transient
        self._generation = 0
        self._last_ns: int | None = None
        self._first_ns: int | None = None
        self._js_pending: collections.OrderedDict = collections.OrderedDict()
        self._odom_pending: collections.OrderedDict = collections.OrderedDict()
        self.last_rejected_names: tuple[str, ...] | None = None
        self.last_reject_reason: str | None = None
        self.last_restart_reason: str | None = None
        self.n_rejected = 0  # all rejections, for a cheap "did this message get rejected" check
        self._received = 0
        self._odom_received = 0
        self._accepted = 0
        self._skipped = 0
        self._discarded = 0
        self._rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._restarts = dict.fromkeys(RESTART_REASONS, 0)
        self._odom_unmatched = 0
        self._odom_malformed = 0

    # --- inputs -------------------------------------------------------------
    def add_joint_state(self, sec: int, nanosec: int, names: Sequence[str], positions,
                        velocities, efforts=()) -> Block | None:
        """One JointState (positions rad, velocities rad/s, efforts N·m); returns a completed `Block` or ``None``."""
        self._received += 1
        x = self._scratch
        reason = ("empty" if len(names) == 0 and len(positions) == 0 and len(velocities) == 0
                  else self._decoder.decode(names, positions, velocities, x, efforts))
        if reason is not None:
            self._reject(reason)
            if reason == "names":
                self.last_rejected_names = tuple(names)
            return None
        stamp = message_fields.stamp_to_ns(sec, nanosec)
        if not self._floating:
            return self._accept(x, stamp)
        base = self._odom_pending.pop(stamp, None)
        if base is None:
            self._stash(self._js_pending, stamp, x.copy(), "unmatched")
            return None
        return self._merge(x, base, stamp)

    def add_odometry(self, sec: int, nanosec: int, position, orientation_xyzw, linear_base,
                     angular_base) -> Block | None:
        """One Odometry (m, quaternion x y z w, m/s and rad/s in the base frame); see `add_joint_state`."""
        return self.add_base(sec, nanosec, (*position, *orientation_xyzw, *linear_base, *angular_base))

    def add_base(self, sec: int, nanosec: int, base: Sequence[float]) -> Block | None:
        """`add_odometry` with its fields as 13 floats: position, orientation x y z w, linear, angular."""
        self._odom_received += 1
        if not self._floating:
            return None
        stamp = message_fields.stamp_to_ns(sec, nanosec)
        x = self._js_pending.pop(stamp, None)
        if x is None:
            self._stash(self._odom_pending, stamp, base, "odom_unmatched")
            return None
        return self._merge(x, base, stamp)

    def add_joint_state_message(self, msg) -> Block | None:
        """`add_joint_state` from a ``sensor_msgs/JointState`` object (rclpy's or rosbags'; read by attribute)."""
        stamp = msg.header.stamp
        return self.add_joint_state(stamp.sec, stamp.nanosec, msg.name, msg.position, msg.velocity, msg.effort)

    def add_odometry_message(self, msg) -> Block | None:
        """`add_odometry` from a ``nav_msgs/Odometry`` object (rclpy's or rosbags'; read by attribute)."""
        stamp, pose, twist = msg.header.stamp, msg.pose.pose, msg.twist.twist
        return self.add_odometry(
            stamp.sec, stamp.nanosec, (pose.position.x, pose.position.y, pose.position.z),
            (pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w),
            (twist.linear.x, twist.linear.y, twist.linear.z),
            (twist.angular.x, twist.angular.y, twist.angular.z))

    def add_joint_state_cdr(self, payload) -> Block | None:
        """`add_joint_state` from a serialized JointState (bytes); one that does not decode is ``malformed``."""
        fields = self._cdr.read(payload)
        if fields is None:
            self._received += 1
            self._reject("malformed")
            return None
        return self.add_joint_state(*fields)

    def add_odometry_cdr(self, payload) -> Block | None:
        """`add_odometry` from a serialized Odometry (bytes); one that does not decode counts as ``odom_malformed``."""
        decoded = cdr.odometry(payload)
        if decoded is None:
            self._odom_received += 1
            self._odom_malformed += 1
            self.last_reject_reason = "odom_malformed"
            self.n_rejected += 1
            return None
        return self.add_base(*decoded)

    def restart(self, reason: str) -> None:
        """Discard the partial block, start a new generation and skip ``transient`` states again."""
        self._restarts[reason] += 1
        self.last_restart_reason = reason
        self._generation += 1
        self._discarded += self._fill
        self._first_ns = None
        self._fill = 0
        self._lead_fill = 0
        self._skip = self.transient

    # --- outputs ------------------------------------------------------------
    @property
    def generation(self) -> int:
        return self._generation

    def counters(self) -> dict[str, int]:
        """Counts since construction, as ``{name: int}``.

        ``received`` JointStates = ``rejected_*`` (JointState reasons) +
        ``pending_joint_states`` + states merged; merged states =
        ``skipped_transient`` + ``accepted``; accepted = states in handed-out
        blocks + ``discarded_partial`` (partial blocks of restarts) + ``filling``.
        ``odom_received`` = ``odom_malformed`` + ``odom_unmatched`` +
        ``pending_odometry`` + odometry merged (floating base).
        """
        return {
            "received": self._received,
            "odom_received": self._odom_received,
            "accepted": self._accepted,
            "skipped_transient": self._skipped,
            "discarded_partial": self._discarded,
            "filling": self._fill,
            "pending_joint_states": len(self._js_pending),
            "pending_odometry": len(self._odom_pending),
            "odom_unmatched": self._odom_unmatched,
            "odom_malformed": self._odom_malformed,
            "generation": self._generation,
            **{f"rejected_{r}": n for r, n in self._rejected.items()},
            **{f"restart_{r}": n for r, n in self._restarts.items()},
        }

    # --- internals ----------------------------------------------------------
    def _reject(self, reason: str) -> None:
        self._rejected[reason] += 1
        self.last_reject_reason = reason
        self.n_rejected += 1

    def _stash(self, pending: collections.OrderedDict, stamp: int, item, reason: str) -> None:
        pending[stamp] = item
        while len(pending) > self._pending_max:
            pending.popitem(last=False)
            if reason == "unmatched":
                self._reject("unmatched")
            else:
                self._odom_unmatched += 1

    def _merge(self, x: np.ndarray, base, stamp: int) -> Block | None:
        reason = message_fields.write_base(base, self.layout, x)
        if reason is not None:
            self._reject(reason)
            return None
        return self._accept(x, stamp)

    def _keep(self, rows: np.ndarray, i: int, x: np.ndarray, stamp: int) -> None:
        rows[i] = x
        if self.layout.has_clock:
            rows[i, -1] = message_fields.ns_to_seconds(stamp)

    def _accept(self, x: np.ndarray, stamp: int) -> Block | None:
        if self._last_ns is not None:
            step = stamp - self._last_ns
            if step < 0:
                self.restart("stamp_backwards")
            elif step == 0:
                self.restart("stamp_repeat")
            elif step > self._max_step_ns:
                self.restart("stamp_gap")
            elif step < 0.5 * self._dt_ns:
                self.restart("stamp_early")
        self._last_ns = stamp
        if self._first_ns is None:
            self._first_ns = stamp
        if self._skip > 0:
            self._skip -= 1
            self._skipped += 1
            self._keep(self._lead, self._lead_fill, x, stamp)
            self._lead_fill += 1
            return None
        self._keep(self._block, self._fill, x, stamp)
        self._stamps[self._fill] = stamp
        self._fill += 1
        self._accepted += 1
        if self._fill < self.hop:
            return None
        block = Block(self._generation, self._block, self._stamps, self._first_ns, self._lead[:self._lead_fill])
        if self._lead_fill:
            self._lead, self._lead_fill = np.empty_like(self._lead), 0
        self._block = np.empty_like(self._block)
        self._stamps = np.empty_like(self._stamps)
        self._fill = 0
        return block


# --- the estimator step --------------------------------------------------------

CHUNKS = 10  # a subsampled block's Jacobians are computed in calls of ceil(hop / CHUNKS) states


class Windowed(NamedTuple):
    """Estimator state of one run: its generation, the QR `lyapunov.StreamState` over the run's
    consecutive fully computed blocks (``None`` before the first, and after a subsampled block
    broke the chain), and the per-state terms of the window (`lyapunov.SampledWindow`)."""

    generation: int | None
    state: lyapunov.StreamState | None
    terms: lyapunov.SampledWindow | None = None


EMPTY_WINDOW = Windowed(None, None)


class Estimate(NamedTuple):
    """What one `feed` reports (per second).

    Attributes:
      spectrum: the QR `lyapunov.WindowEstimate` of the run's latest fully
        computed stretch; ``None`` when this block was subsampled.
      sampled: `lyapunov.stratified_estimate` of the last ``window`` states.
      complete: the window is an estimate to publish: ``window`` valid steps
        of consecutive full blocks (the spectrum too), or ``window`` states of
        which some were subsampled (L_λ and its standard error only).
      has_spectrum: the window's spectrum (``spectrum.exponents``) is valid.
      robustness: the window's L_λ (``spectrum.sum`` when ``has_spectrum``,
        else ``sampled.value``); NaN unless ``complete``.
      stderr: its standard error (0 for a fully computed window).
    """

    spectrum: lyapunov.WindowEstimate | None
    sampled: lyapunov.SampledL
    complete: bool
    has_spectrum: bool
    robustness: float
    stderr: float


def chunk_size(hop: int) -> int:
    """States per Jacobian call of a subsampled block (a few compiled batch sizes, see `sample_sizes`)."""
    return max(lyapunov.PER_STRATUM, -(-int(hop) // CHUNKS))


def sample_sizes(hop: int) -> tuple[int, ...]:
    """The states per block a subsample may have, ascending: 2, the multiples of `chunk_size` below ``hop``, ``hop``.

    Their Jacobians are computed in calls of 2, `chunk_size` or ``hop``
    states, so a backend that compiles per batch size compiles three programs.
    """
    c = chunk_size(hop)
    return tuple(sorted({min(hop, lyapunov.PER_STRATUM), hop, *(k * c for k in range(1, CHUNKS) if k * c < hop)}))


def sample_size(hop: int, fraction: float) -> int:
    """The largest of `sample_sizes` at most ``fraction · hop`` (the smallest if none is)."""
    sizes = sample_sizes(hop)
    fitting = [m for m in sizes if m <= fraction * hop + 1e-9]
    return fitting[-1] if fitting else sizes[0]


def subsample(block: Block, m: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """`lyapunov.stratified_sample` of ``m`` of ``block``'s states: ``(indices (m,), strata (hop,))``.

    A pure function of ``(seed, the run's first stamp, the block's first
    stamp, hop, m)``: the live monitor and ``lyap bag`` draw the same states
    of the same recording.
    """
    hop = block.states.shape[0]
    key = (int(seed), int(block.first_ns), int(block.stamps[0]), hop, int(m))
    return lyapunov.stratified_sample(hop, int(m), key)


def _jacobian_calls(jacobian_fn, states: np.ndarray, theta, hop: int):
    """Jacobians of ``states (m, state_dim)`` in calls of ``hop``, 2 or `chunk_size` states (one call
    where ``jacobian_fn.any_batch``: every batch size runs without a compile, with the same values)."""
    m = states.shape[0]
    if m == hop or m <= lyapunov.PER_STRATUM or getattr(jacobian_fn, "any_batch", False):
        return jacobian_fn(states, theta)
    c = chunk_size(hop)
    parts = [jacobian_fn(states[i:i + c], theta) for i in range(0, m, c)]
    return np.concatenate([p.jacobians for p in parts]), np.concatenate([p.finite for p in parts])


def log_abs_det(jacs: np.ndarray, finite: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``log|det J_i|`` per step ``(n,)`` of ``jacs (n, d, d)`` and whether each is valid (finite, non-singular)."""
    safe = np.where(finite[:, None, None], jacs, np.eye(jacs.shape[1]))
    _, value = np.linalg.slogdet(safe)
    return value, finite & np.isfinite(value)


def feed(est: Windowed, generation: int, states: np.ndarray, jacobian_fn, theta, *, method: str,
         window: int, dt: float, sample: tuple[np.ndarray, np.ndarray] | None = None
         ) -> tuple[Windowed, Estimate, int]:
    """Advance ``est`` by the Jacobians of ``states (hop, state_dim)`` (one `Block`'s states).

    A block of a new generation (the stream restarted) starts a fresh
    estimator.  A full block (``sample`` None) advances the QR estimator as
    well as the window's per-state terms; ``method="qr"`` gives Lyapunov
    exponents, ``"svd"`` the paper's per-step estimator, whose window sums
    alone are Lyapunov quantities (docs/design.md#qr-or-svd).  A subsampled
    block (``sample`` from `subsample`) computes only the drawn states'
    Jacobians: it enters L_λ's stratified estimate, and it breaks the chain
    the spectrum needs (the QR estimator starts afresh at the next full block).

    Args:
      est: from `EMPTY_WINDOW` or a previous `feed`.
      generation: the block's generation; a change restarts the estimator.
      states: ``(hop, state_dim)`` consecutive states.
      jacobian_fn: a `lyap_monitor.jacobians.JacobianFn` of the robot.
      theta: parameter values the Jacobians are evaluated with.
      method: ``"qr"`` or ``"svd"``.
      window: window length [steps].
      dt: seconds per step.
      sample: ``(indices (m,), strata (hop,))`` of `subsample`, or ``None`` for every state.

    Returns:
      ``(new Windowed, Estimate, number of non-finite Jacobians)``.
    """
    hop = states.shape[0]
    if generation != est.generation or est.terms is None:
        est = Windowed(generation, None, lyapunov.sampled_init(window))
    indices, strata = sample if sample is not None else (np.arange(hop), np.zeros(hop, dtype=np.int64))
    full = indices.shape[0] == hop
    jacs, finite = _jacobian_calls(jacobian_fn, states[indices], theta, hop)
    log_det, valid = log_abs_det(jacs, finite)
    terms = lyapunov.sampled_update(est.terms, strata, indices, log_det, valid, dt)
    sampled = lyapunov.stratified_estimate(terms)
    state, spectrum = None, None
    if full:
        state = est.state if est.state is not None else lyapunov.stream_init(jacobian_fn.system.tangent_dim,
                                                                               window)
        state, spectrum = lyapunov.stream_update(state, jacs, dt, method=method)
    has_spectrum = spectrum is not None and spectrum.n_window >= window
    complete = has_spectrum or (sampled.n_states >= window and sampled.fraction < 1.0)
    robustness = spectrum.sum if has_spectrum else (sampled.value if complete else float("nan"))
    stderr = 0.0 if has_spectrum else (sampled.stderr if complete else float("nan"))
    return (Windowed(generation, state, terms), Estimate(spectrum, sampled, complete, has_spectrum,
                                                         float(robustness), float(stderr)),
            int(np.sum(~finite)))
