"""How many of a block's states the monitor computes Jacobians of, within its latency budget (no ROS).

The worker measures what a Jacobian and a block's other work cost (`Costs`,
wall seconds, exponential averages) and, for each block it takes, picks the
largest of `lyap_monitor.samples.sample_sizes` whose work ends within `AIM`
of the block's deadline (its own wait and the blocks still waiting counted) and
within `AIM` of the interval between blocks (the rest is left for what the
averages did not foresee), so that no backlog builds up
(docs/monitor.md#a-latency-budget-instead-of-a-backlog).
"""
from __future__ import annotations

import math
import time
from typing import NamedTuple

from lyap_monitor import samples

AIM = 0.75  # share of the latency budget a block's planned wait and work may take (the rest: the unforeseen)
SMOOTHING = 0.3  # weight of the newest measurement in the averages (a one-off spike adds 30 %)


class Costs(NamedTuple):
    """Measured wall seconds: per Jacobian, per block beside its Jacobians (full / subsampled), and per
    call of the Jacobian function beside its states (`calibrate`)."""

    per_jacobian_s: float
    full_block_s: float
    sampled_block_s: float
    per_call_s: float = 0.0


UNKNOWN = Costs(math.nan, math.nan, math.nan)


def calibrate(small: tuple[int, float], large: tuple[int, float]) -> tuple[float, float]:
    """``(per call, per Jacobian)`` seconds from two timed calls ``(states, seconds)`` of different sizes."""
    (n1, t1), (n2, t2) = small, large
    per = max((t2 - t1) / (n2 - n1), 0.0) if n2 != n1 else t2 / n2
    return max(t1 - n1 * per, 0.0), per if per > 0 else t2 / n2


def calls(m: int, hop: int, any_batch: bool = False) -> int:
    """Jacobian calls a block of ``m`` computed states takes (`samples.feed`'s batch sizes; one with
    ``any_batch``, a Jacobian function that takes any batch size)."""
    return 1 if any_batch or m == hop or m <= samples.sample_sizes(hop)[0] else -(-m // samples.chunk_size(hop))


def smoothed(old: float, new: float) -> float:
    """Exponential average of a measurement (the first one is taken as it is)."""
    return new if not math.isfinite(old) else (1 - SMOOTHING) * old + SMOOTHING * new


def observe(costs: Costs, *, n_jacobians: int, n_calls: int, full: bool, jacobian_s: float,
            block_s: float) -> Costs:
    """``costs`` updated by one block: ``n_jacobians`` in ``n_calls`` calls took ``jacobian_s``, the block ``block_s``."""
    per = smoothed(costs.per_jacobian_s, max(jacobian_s - n_calls * costs.per_call_s, 0.0) / max(n_jacobians, 1))
    rest = max(0.0, block_s - jacobian_s)
    if full:
        return costs._replace(per_jacobian_s=per, full_block_s=smoothed(costs.full_block_s, rest))
    # A subsampled block also pulls the full block's cost towards its own: a one-off spike (a first
    # block's set-up) must not keep the worker from ever trying a full block again.
    return costs._replace(per_jacobian_s=per, sampled_block_s=smoothed(costs.sampled_block_s, rest),
                          full_block_s=(smoothed(costs.full_block_s, rest) if math.isfinite(costs.full_block_s)
                                        else math.nan))


def states_to_compute(costs: Costs, hop: int, *, queued: int, max_latency_s: float,
                      waited_s: float = 0.0, interval_s: float = math.inf, max_fraction: float = 1.0,
                      any_batch: bool = False) -> int:
    """The states of the next block whose Jacobians fit the budget (one of `samples.sample_sizes`).

    Two bounds: the deadline (its work and the least work of each of the
    ``queued`` blocks behind it end within `AIM` of what its wait so far,
    ``waited_s``, left of ``max_latency_s``) and the rate (its work ends within
    `AIM` of ``interval_s``, when the next block arrives, so no queue forms).

    Args:
      costs: measured `Costs`.
      hop: states per block.
      queued: blocks waiting behind it (each needs at least the smallest size).
      max_latency_s: the budget from a block's last state to its publication [s].
      waited_s: how long the block has waited for the worker already [s].
      interval_s: measured seconds between blocks (inf: unknown).
      max_fraction: the largest share of the block's states to compute.
      any_batch: the Jacobian function computes any batch in one call (`calls`).
    """
    sizes = samples.sample_sizes(hop)
    c = costs.per_jacobian_s
    if not math.isfinite(c) or c <= 0:
        return samples.sample_size(hop, max_fraction)

    def known(seconds: float) -> float:
        return seconds if math.isfinite(seconds) else 0.0

    waiting = queued * (known(costs.sampled_block_s) + sizes[0] * c)
    left = min(AIM * (max_latency_s - waited_s) - waiting, AIM * interval_s if math.isfinite(interval_s) else math.inf)

    def work(m: int) -> float:
        return known(costs.full_block_s if m == hop else costs.sampled_block_s) + m * c \
            + calls(m, hop, any_batch) * costs.per_call_s
    allowed = [m for m in sizes if m <= max_fraction * hop + 1e-9] or sizes[:1]
    fitting = [m for m in allowed if work(m) <= left]
    return fitting[-1] if fitting else sizes[0]


class TimedJacobians:
    """A `lyap_monitor.jacobians.JacobianFn` that adds the wall seconds of its calls to ``seconds``
    and counts them in ``calls``."""

    def __init__(self, fn):
        self.fn, self.system, self.seconds, self.calls = fn, fn.system, 0.0, 0
        self.any_batch = fn.any_batch

    def __call__(self, states, params):
        self.calls += 1
        start = time.perf_counter()
        try:
            return self.fn(states, params)
        finally:
            self.seconds += time.perf_counter() - start

    def close(self) -> None:
        """Close the wrapped function (its threads)."""
        self.fn.close()
