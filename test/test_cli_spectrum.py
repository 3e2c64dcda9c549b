"""`lyap spectrum` as a user runs it: a real subprocess of the installed entry point."""
import json
import os
import subprocess
import sys

import pytest

import independent_flows

LYAP = [sys.executable, "-m", "lyap_monitor.cli"]


def run_lyap(*args, timeout=300):
    return subprocess.run([*LYAP, *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_vanderpol_json_has_paper_values_and_keys():
    proc = run_lyap("spectrum", "vanderpol", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out) == {"system", "method", "dt", "steps", "exponents", "exponents_per_step", "sum",
                        "n_dropped"}
    assert out["system"] == "vanderpol" and out["method"] == "qr" and out["dt"] == 1e-3
    assert out["steps"] == 100_000 and out["n_dropped"] == 0
    lam = out["exponents"]
    flow = independent_flows.vanderpol_cycle_exponents(2.0)  # the continuous limit cycle (scipy): (0, -2.383)
    assert abs(lam[0] - flow[0]) < 0.02 and abs(lam[1] - flow[1]) < 0.03  # Euler's O(dt), the transient
    assert lam[0] >= lam[1]
    assert abs(out["exponents_per_step"][1] - lam[1] * 1e-3) < 1e-12


def test_table_states_units():
    proc = run_lyap("spectrum", "logistic", "--steps", "2000", "--method", "svd")
    assert proc.returncode == 0, proc.stderr
    assert "1/s" in proc.stdout and "1/step" in proc.stdout
    assert "only the sum" in proc.stdout


@pytest.mark.parametrize("args,fragment", [
    (("spectrum", "no_such_system"), "unknown system 'no_such_system'"),
    (("spectrum", "vanderpol", "--steps", "0"), "--steps"),
    (("spectrum", "vanderpol", "--dt", "-1"), "--dt"),
])
def test_user_errors_exit_2_with_one_line(args, fragment):
    proc = run_lyap(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0]
    assert "Traceback" not in proc.stderr


def test_params_file_errors(tmp_path):
    bad_key = tmp_path / "bad.yaml"
    bad_key.write_text("mu: 2.0\nnu: 1.0\n")
    negative = tmp_path / "neg.json"
    negative.write_text('{"mu": -1}')
    nan = tmp_path / "nan.yaml"
    nan.write_text("mu: .nan\n")
    for path, fragment in [(bad_key, "unknown parameter 'nu'"), (negative, "outside"),
                           (nan, "non-finite"), (tmp_path / "missing.yaml", "cannot read")]:
        proc = run_lyap("spectrum", "vanderpol", "--steps", "10", "--params", str(path))
        assert proc.returncode == 2, (path, proc.stderr)
        assert fragment in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_params_file_changes_the_result(tmp_path):
    path = tmp_path / "mu.yaml"
    path.write_text("mu: 1.0\n")
    base = json.loads(run_lyap("spectrum", "vanderpol", "--steps", "20000", "--json").stdout)
    changed = json.loads(run_lyap("spectrum", "vanderpol", "--steps", "20000", "--json",
                                  "--params", str(path)).stdout)
    assert abs(changed["sum"] - base["sum"]) > 0.1
