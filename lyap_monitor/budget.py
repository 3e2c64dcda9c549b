"""How many of a block's states the monitor computes Jacobians of, within its latency budget (no ROS).

The worker measures what a Jacobian and a block's other work cost (`Costs`,
wall seconds, exponential averages) and, for each block it takes, picks the
largest of `lyap_monitor.samples.sample_sizes` whose work ends within `AIM`
of the latency budget (counting the blocks still waiting; the rest is left for
what the averages did not foresee) and within `UTILISATION` of the interval
between blocks, so that no backlog builds up
(docs/monitor.md#a-latency-budget-instead-of-a-backlog).
"""
from __future__ import annotations

import math
import time
from typing import NamedTuple

from lyap_monitor import samples

UTILISATION = 0.85  # share of the interval between blocks the worker may spend on one block
AIM = 0.75  # share of the latency budget a block's planned wait and work may take (the rest: the unforeseen)
SMOOTHING = 0.3  # weight of the newest measurement in the averages (a rise of a cost is taken at once)


class Costs(NamedTuple):
    """Measured wall seconds: per Jacobian, and per block beside its Jacobians (full / subsampled)."""

    per_jacobian_s: float
    full_block_s: float
    sampled_block_s: float


def smoothed(old: float, new: float) -> float:
    """Exponential average of a measurement (the first one is taken as it is)."""
    return new if not math.isfinite(old) else (1 - SMOOTHING) * old + SMOOTHING * new


def average(old: float, new: float) -> float:
    """Exponential average of a cost as it falls; a rise (and the first measurement) is taken at once."""
    return new if not math.isfinite(old) or new > old else smoothed(old, new)


def observe(costs: Costs, *, n_jacobians: int, full: bool, jacobian_s: float, block_s: float) -> Costs:
    """``costs`` updated by one block: ``n_jacobians`` took ``jacobian_s``, the whole block ``block_s``."""
    per = average(costs.per_jacobian_s, jacobian_s / max(n_jacobians, 1))
    rest = max(0.0, block_s - jacobian_s)
    if full:
        return Costs(per, average(costs.full_block_s, rest), costs.sampled_block_s)
    return Costs(per, costs.full_block_s, average(costs.sampled_block_s, rest))


def states_to_compute(costs: Costs, hop: int, *, age_s: float, queued: int, interval_s: float,
                      max_latency_s: float, max_fraction: float = 1.0) -> int:
    """The states of the next block whose Jacobians fit the budget (one of `samples.sample_sizes`).

    Args:
      costs: measured `Costs`.
      hop: states per block.
      age_s: seconds since the block's last state arrived.
      queued: blocks waiting behind it (each needs at least the smallest size).
      interval_s: measured seconds between blocks (NaN: unknown).
      max_latency_s: the budget from a block's last state to its publication.
      max_fraction: the largest share of the block's states to compute.
    """
    sizes = samples.sample_sizes(hop)
    c = costs.per_jacobian_s
    if not math.isfinite(c) or c <= 0:
        return samples.sample_size(hop, max_fraction)

    def known(seconds: float) -> float:
        return seconds if math.isfinite(seconds) else 0.0

    waiting = queued * (known(costs.sampled_block_s) + sizes[0] * c)

    def fits(m: int) -> bool:
        work = known(costs.full_block_s if m == hop else costs.sampled_block_s) + m * c
        on_time = age_s + work + waiting <= AIM * max_latency_s
        return on_time and (not math.isfinite(interval_s) or work <= UTILISATION * interval_s)
    allowed = [m for m in sizes if m <= max_fraction * hop + 1e-9] or sizes[:1]
    fitting = [m for m in allowed if fits(m)]
    return fitting[-1] if fitting else sizes[0]


class TimedJacobians:
    """A `lyap_monitor.jacobians.JacobianFn` that adds the wall seconds of its calls to ``seconds``."""

    def __init__(self, fn):
        self.fn, self.system, self.seconds = fn, fn.system, 0.0

    def __call__(self, states, params):
        start = time.perf_counter()
        try:
            return self.fn(states, params)
        finally:
            self.seconds += time.perf_counter() - start
