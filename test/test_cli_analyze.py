"""``lyap analyze`` and ``lyap figure``: outputs and one-line exit-2 errors (issue 3)."""
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import independent_fd as ref
import independent_flows

from lyap_monitor.cli import main

LYAP = [sys.executable, "-m", "lyap_monitor.cli"]


def _run_main(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_the_command_keeps_its_compiled_programs_in_the_cache_directory(tmp_path):
    """A run fills ``$LYAP_MONITOR_COMPILE_CACHE``; a second run loads from it and gives the same
    numbers; a directory that cannot be made costs only the cache (one warning line)."""
    def analyze(cache):
        env = {**os.environ, "LYAP_MONITOR_COMPILE_CACHE": str(cache)}
        proc = subprocess.run(LYAP + ["analyze", "vanderpol", "--steps", "200", "--json"],
                              capture_output=True, text=True, env=env, timeout=300)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr
    cache = tmp_path / "cache"
    first, _ = analyze(cache)
    entries = sorted(p.name for p in cache.iterdir())
    assert entries  # every program is kept (no minimum compile time for the command)
    second, _ = analyze(cache)
    assert second["exponents"] == first["exponents"]
    assert sorted(p.name for p in cache.iterdir()) == entries  # nothing new to compile
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    third, err = analyze(blocker / "cache")
    assert third["exponents"] == first["exponents"] and "warning: no compilation cache" in err


@pytest.mark.parametrize("flags, backend, rel", [([], "mjx", 1e-5), (["--backend", "fd"], "fd", 1e-6)])
def test_analyze_manipulator_json_subprocess(flags, backend, rel):
    """The real entry point, with a built-in robot's default backend (MJX autodiff) and with ``fd``: the
    nominal arm's L_λ over 2 s and its batch-means error bar are the independent reference's
    (test/independent_fd.py, centred FD: -21.24 1/s)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=false"}
    proc = subprocess.run(LYAP + ["analyze", "manipulator", *flags, "--json"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["backend"] == backend and out["steps"] == 2000 and out["dt"] == pytest.approx(1e-3)
    assert out["tangent_dim"] == 4
    assert out["sum"] == pytest.approx(ref.manipulator_robustness(), rel=rel)
    assert sum(out["exponents"]) == pytest.approx(out["sum"], rel=1e-12)
    assert out["exponents"] == sorted(out["exponents"], reverse=True)
    # the batch-means error bar of the sum: 10 blocks of 200 steps of the reference's log|det| per step
    blocks = [b.mean() for b in np.array_split(ref.manipulator_logdets(), 10)]
    assert out["sum_stderr"] == pytest.approx(np.std(blocks, ddof=1) / np.sqrt(10) / 1e-3, rel=1e-3)
    assert out["n_dropped"] == 0
    assert set(out["wall_s"]) == {"rollout", "jacobians", "total"}


def test_analyze_vanderpol_mjx_text(capsys):
    """Plain systems use the MJX (jacfwd) backend; Van der Pol μ=2 over 20 s: λ ≈ (0, −2.4) 1/s."""
    code, out, err = _run_main(capsys, ["analyze", "vanderpol", "--steps", "20000", "--transient", "2000"])
    assert code == 0, err
    assert "robustness L_lambda" in out and "1/s" in out
    rows = {ln.split()[0]: float(ln.split()[1]) for ln in out.splitlines() if ln.strip()[:2] in ("1 ", "2 ")}
    # the same 18 s by the numpy rewrite of the Euler map (printed to 1e-6 1/s); λ1 near 0 on the cycle
    expected = independent_flows.euler_vanderpol_qr(2.0, 1e-3, 18000, transient=2000)
    assert [rows["1"], rows["2"]] == pytest.approx(expected.tolist(), abs=2e-6)
    assert abs(rows["1"]) < 0.1 and rows["2"] < -2.0
    line = [ln for ln in out.splitlines() if ln.strip().startswith("1 ")][0]
    # stderr: the progress line (not a terminal), and the unresolved-λ1 warning exactly when the
    # error bar exceeds |λ1| (λ1 of a limit cycle is 0: here it is expected)
    assert "lyap analyze: mjx Jacobians 22000/22000 states in " in err, err
    lam1, err1 = float(line.split()[1]), float(line.split()[2])
    assert ("warning: lambda1 = " in err) == (err1 > abs(lam1)), (line, err)


def test_analyze_says_when_an_error_bar_exceeds_its_value():
    """The issue's 7-DoF arm numbers: −1.00 ± 3.5 1/s after 1000 steps warns and suggests more steps
    (1/sqrt scaling to half the value: 49 000); −0.42 ± 0.11 after 20 000 does not."""
    from lyap_monitor.cli.analyze import unresolved_warning

    def out(lam1, err1, steps, total=-30.0, total_err=1.0):
        return {"exponents": np.array([lam1, -5.0]), "exponents_stderr": np.array([err1, 0.1]), "sum": total,
                "sum_stderr": total_err, "steps": steps}
    text = unresolved_warning(out(-1.00, 3.5, 1000))
    assert "lambda1 = -1 +- 3.5 1/s" in text and "error bar is larger than the value" in text
    assert int(text.rsplit("--steps ", 1)[1]) == 50000  # 1000 * (2 * 3.5 / 1.0)^2 = 49 000, one digit
    assert unresolved_warning(out(-0.42, 0.11, 20000)) is None
    assert "L_lambda = -0.5 +- 2 1/s" in unresolved_warning(out(-0.42, 0.11, 20000, total=-0.5, total_err=2.0))
    assert unresolved_warning(out(-0.42, float("nan"), 20000)) is None  # no error bar (too few blocks)


@pytest.mark.parametrize("argv, needle", [
    (["analyze", "nosuchrobot"], "unknown system"),
    (["analyze", "vanderpol", "--backend", "fd"], "needs a MuJoCo robot"),
    (["analyze", "manipulator", "--steps", "0"], "--steps"),
])
def test_analyze_usage_errors_exit_2_with_one_line(capsys, argv, needle):
    code, out, err = _run_main(capsys, argv)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err


@pytest.mark.parametrize("content, needle", [
    ("Kp: [1, 2]\nbogus: 3\n", "unknown parameter 'bogus'"),
    ("m: [-1.0, 0.5]\n", "outside"),
    ('{"L": [.nan, 1.0]}', "non-finite"),
    ("- just\n- a list\n", "mapping"),
])
def test_analyze_bad_parameter_files_exit_2(capsys, tmp_path: pathlib.Path, content, needle):
    path = tmp_path / "params.yaml"
    path.write_text(content)
    code, out, err = _run_main(capsys, ["analyze", "manipulator", "--params", str(path)])
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err


def test_figure_vanderpol_small(capsys, tmp_path):
    code, out, err = _run_main(capsys, ["figure", "vanderpol", "--out", str(tmp_path), "--ics", "3",
                                        "--seconds", "5"])
    assert code == 0, err
    png = tmp_path / "vanderpol_spectrum.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert "sum" in out


def test_figure_spider_gains_small_grid_orders_damping(capsys, tmp_path):
    """2×2 grid over 60 steps (in the air): the high-kd row is the more negative one."""
    from lyap_monitor.cli import figure
    from lyap_monitor import systems
    spider = systems.get("spider")
    sums, dropped, heights = figure.gain_grid_robustness(
        spider, {"kp": np.array([2.0, 150.0, 2.0, 150.0]), "kd": np.array([0.1, 0.1, 6.0, 6.0])}, 60)
    assert heights.shape == (4, 60) and heights[0, 0] == pytest.approx(1.0) and dropped.sum() == 0
    assert max(sums[2:]) < min(sums[:2]) < 0
    code, out, err = _run_main(capsys, ["figure", "spider-gains", "--out", str(tmp_path), "--grid", "2",
                                        "--steps", "20"])
    assert code == 0, err
    assert (tmp_path / "spider_gains.png").stat().st_size > 10_000


def test_figure_usage_errors(capsys, tmp_path):
    code, _, err = _run_main(capsys, ["figure", "spider-gains", "--out", str(tmp_path), "--grid", "1"])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--grid" in err


DOUBLE_PENDULUM_XML = """
<mujoco><option timestep="0.001" gravity="0 0 -9.81" integrator="Euler"/>
  <worldbody><body><joint name="shoulder" type="hinge" axis="0 1 0" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/>
      <body pos="0 0 -0.5"><joint name="elbow" type="hinge" axis="0 1 0" damping="0.05"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/></body></body></worldbody>
  <actuator><motor joint="shoulder"/><motor joint="elbow"/></actuator>
  <keyframe><key name="home" qpos="0 0"/><key name="up" qpos="2.5 1.0"/></keyframe>
</mujoco>
"""


def test_analyze_model_starts_at_the_keyframe_asked_for(capsys, tmp_path):
    """``--keyframe``: the rollout of a user's model starts there (default ``home``); L_λ against the
    independent reference (test/independent_fd.py) from each keyframe; an unknown one is one error line."""
    import mujoco
    path = tmp_path / "pendulum.xml"
    path.write_text(DOUBLE_PENDULUM_XML)
    model = mujoco.MjModel.from_xml_path(str(path))
    sums = {}
    for keyframe, q0 in (("home", [0.0, 0.0]), ("up", [2.5, 1.0])):
        flags = ["--keyframe", keyframe] if keyframe == "up" else []  # home: the default
        code, out, err = _run_main(capsys, ["analyze", "--model", str(path), *flags, "--steps", "300",
                                            "--transient", "0", "--json"])
        assert code == 0, err
        sums[keyframe] = json.loads(out.strip().splitlines()[-1])["sum"]
        passive = lambda q, v, i: np.zeros(2)  # noqa: E731  (the model's own motors, ctrl 0)
        states = ref.rollout(model, q0, [0.0, 0.0], np.zeros(0), passive, 1, 300)
        expected = np.mean([np.linalg.slogdet(j)[1] for j in ref.jacobians(model, states, passive, 1)])
        assert sums[keyframe] == pytest.approx(expected / model.opt.timestep, rel=1e-6), keyframe
    assert sums["up"] != pytest.approx(sums["home"], rel=1e-2)
    code, _, err = _run_main(capsys, ["analyze", "--model", str(path), "--keyframe", "sideways"])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "no keyframe 'sideways'" in err, err


def test_analyze_initial_states_spread_and_seed(capsys):
    """``--spread`` 0 starts every state at x0 (identical sums); a seed fixes the draw, another seed draws others."""
    def sums(*flags):
        code, out, err = _run_main(capsys, ["analyze", "vanderpol", "--initial-states", "3", "--steps", "2000",
                                            "--transient", "0", *flags, "--json"])
        assert code == 0, err
        doc = json.loads(out.strip().splitlines()[-1])
        return doc["sums"], doc
    at_x0, doc = sums("--spread", "0")
    assert doc["spread"] == 0 and at_x0 == pytest.approx([at_x0[0]] * 3, rel=0, abs=1e-12)
    first, doc = sums("--spread", "0.5", "--seed", "1")
    assert doc["seed"] == 1 and len(set(first)) == 3
    assert sums("--spread", "0.5", "--seed", "1")[0] == first
    assert sums("--spread", "0.5", "--seed", "2")[0] != pytest.approx(first, rel=1e-6)
