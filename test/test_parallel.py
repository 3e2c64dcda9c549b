"""Sharded batch work: the same results on 1 device and on 4 (forced host devices)."""
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lyap_monitor import lyapunov, parallel, systems
from lyap_monitor.errors import UserError

N_IC, N_STEPS = 6, 3000  # 6 is not a multiple of 4: exercises the padding

SCRIPT = """
import json, sys
import numpy as np
import lyap_monitor, jax
from lyap_monitor import lyapunov, parallel, systems
vdp = systems.get("vanderpol")
params = dict(vdp.params)
x0s = np.asarray(json.loads(sys.argv[1]))
def one(x0):
    return lyapunov.exponents_per_step(vdp.step, x0, {n}, params=params)
lam, n_valid = parallel.map_batched(one, x0s, inner=sys.argv[2])
print(json.dumps({{"devices": jax.device_count(), "lam": np.asarray(lam).tolist(),
                  "n_valid": np.asarray(n_valid).tolist()}}))
""".format(n=N_STEPS)


def initial_conditions():
    return np.random.default_rng(0).uniform(-3, 3, size=(N_IC, 2))


def single_device_reference():
    vdp = systems.get("vanderpol")
    return np.stack([np.asarray(lyapunov.exponents_per_step(vdp.step, x0, N_STEPS, params=dict(vdp.params))[0])
                     for x0 in initial_conditions()])


def run_forced_devices(n_devices, inner):
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={n_devices}"}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(initial_conditions().tolist()), inner],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("inner", ["map", "vmap"])
def test_four_devices_equal_single_device(inner):
    out = run_forced_devices(4, inner)
    assert out["devices"] == 4
    np.testing.assert_allclose(np.asarray(out["lam"]), single_device_reference(), rtol=0, atol=1e-12)
    assert out["n_valid"] == [N_STEPS] * N_IC


def test_in_process_map_batched_matches_loop():
    vdp = systems.get("vanderpol")
    params = dict(vdp.params)

    def one(x0):
        return lyapunov.exponents_per_step(vdp.step, x0, N_STEPS, params=params)[0]
    lam = parallel.map_batched(one, jnp.asarray(initial_conditions()))
    np.testing.assert_allclose(np.asarray(lam), single_device_reference(), rtol=0, atol=1e-12)


def test_bad_batches_raise():
    with pytest.raises(ValueError, match="leading size"):
        parallel.map_batched(lambda a, b: a + b, np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="batch mode"):
        parallel.map_batched(lambda a: a, np.zeros(3), inner="pmap")


def test_distributed_env_is_validated(monkeypatch):
    monkeypatch.setenv("LYAP_COORDINATOR", "localhost:1234")
    monkeypatch.delenv("LYAP_NUM_PROCESSES", raising=False)
    with pytest.raises(UserError, match="LYAP_NUM_PROCESSES"):
        parallel.initialize_distributed()
    monkeypatch.delenv("LYAP_COORDINATOR")
    assert parallel.initialize_distributed() is False
    assert jax.process_count() == 1


OPT_SCRIPT = """
import json
import lyap_monitor, jax
from lyap_monitor import optimize, systems
res = optimize.optimize(systems.get("vanderpol"), iterations=2, learning_rate=0.05, horizon_steps=300,
                        n_starts=6, seed=0)
print(json.dumps({"devices": jax.device_count(),
                  "losses": [h["loss"] for h in res.history],
                  "robustness": res.optimized.robustness}))
"""


def test_multi_start_optimisation_on_four_devices_equals_one():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    proc = subprocess.run([sys.executable, "-c", OPT_SCRIPT], capture_output=True, text=True, env=env,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    four = json.loads(proc.stdout.strip().splitlines()[-1])
    from lyap_monitor import optimize
    one = optimize.optimize(systems.get("vanderpol"), iterations=2, learning_rate=0.05, horizon_steps=300,
                            n_starts=6, seed=0)
    assert four["devices"] == 4
    np.testing.assert_allclose(four["losses"], [h["loss"] for h in one.history], rtol=0, atol=1e-12)
    assert abs(four["robustness"] - one.optimized.robustness) < 1e-12


SWEEP_SCRIPT = """
import json
import numpy as np
import lyap_monitor, jax
from lyap_monitor import systems
from lyap_monitor.cli.figure import gain_grid_robustness
sums, dropped, heights = gain_grid_robustness(systems.get("spider"), {"kp": np.array([5.0, 50.0, 100.0]),
                                              "kd": np.array([0.5, 2.0, 4.0])}, 20, backend="mjx")
print(json.dumps({"devices": jax.device_count(), "sums": sums.tolist(), "heights": heights.tolist()}))
"""


@pytest.mark.slow
def test_spider_sweep_on_four_devices_equals_one():
    results = []
    for n in (4, 1):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={n}"}
        proc = subprocess.run([sys.executable, "-c", SWEEP_SCRIPT], capture_output=True, text=True, env=env,
                              timeout=1200)
        assert proc.returncode == 0, proc.stderr
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    assert [r["devices"] for r in results] == [4, 1]
    np.testing.assert_allclose(results[0]["sums"], results[1]["sums"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(results[0]["heights"], results[1]["heights"], rtol=0, atol=1e-12)


def test_analyze_initial_states_cli_sharded_equals_single_device():
    args = [sys.executable, "-m", "lyap_monitor.cli", "analyze", "vanderpol", "--initial-states", "6",
            "--steps", "20000", "--transient", "5000", "--json"]
    outs = []
    for n in (4, 1):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={n}"}
        proc = subprocess.run(args, capture_output=True, text=True, env=env, timeout=300)
        assert proc.returncode == 0, proc.stderr
        outs.append(json.loads(proc.stdout))
    assert [o["devices"] for o in outs] == [4, 1]
    np.testing.assert_allclose(outs[0]["sums"], outs[1]["sums"], rtol=0, atol=1e-12)
    assert len(outs[1]["sums"]) == 6 and outs[1]["n_dropped"] == 0
    # Every start converges to the limit cycle: λ ≈ (0, -2.4) 1/s after 20 s.
    assert abs(outs[1]["exponents"][0]) < 0.1 and abs(outs[1]["exponents"][1] + 2.4) < 0.1
