"""``lyap bag``: offline spectrum of rosbag2 recordings (MCAP and sqlite3), counters and errors."""
from __future__ import annotations

import json
import math
import pathlib
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest

import independent_fd as ref

import lyap_monitor  # noqa: F401  (float64, XLA flag)
from lyap_monitor import bag, jacobians, message_fields, systems
from lyap_monitor.monitor_settings import MonitorSettings
from lyap_monitor.cli import main

SYSTEM = systems.get("manipulator")
LAYOUT = message_fields.layout_for(SYSTEM)
DT_NS = int(round(SYSTEM.dt * 1e9))
N, WINDOW, HOP, TRANSIENT = 700, 200, 50, 100
ARGS = ["--robot", "manipulator", "--window", str(WINDOW), "--hop", str(HOP), "--transient", str(TRANSIENT),
        "--backend", "fd"]


@pytest.fixture(scope="module")
def run_states():
    return jacobians.c_trajectory(SYSTEM, SYSTEM.params, N)


def records(states, names=LAYOUT.joint_names, topic="/joint_states", faults=None):
    """JointState records of ``states`` at stamps k·dt; ``faults[k]`` = extra (names, pos, vel) before state k."""
    out = []
    for k, x in enumerate(states):
        for names_f, pos_f, vel_f in (faults or {}).get(k, []):
            out.append((topic, bag.JOINT_STATE, k * DT_NS, bag.joint_state_message(k * DT_NS, names_f, pos_f, vel_f)))
        pos, vel = message_fields.joint_fields(x, LAYOUT)
        order = [1, 0] if k % 2 else [0, 1]  # reordered names are accepted
        out.append((topic, bag.JOINT_STATE, k * DT_NS,
                    bag.joint_state_message(k * DT_NS, [names[i] for i in order], pos[order], vel[order])))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_spectrum_matches_batch_estimator(tmp_path, run_states, storage):
    bag.write_bag(tmp_path / "run", records(run_states), storage=storage)
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "run"), *ARGS, "--out", str(out)]) == 0
    result = json.loads((out / "spectrum.json").read_text())
    n_windows = (N - TRANSIENT) // HOP
    assert result["windows"] == n_windows and result["counters"]["accepted"] == N - TRANSIENT
    assert (out / "spectrum.png").stat().st_size > 10_000
    csv = (out / "spectrum.csv").read_text().splitlines()
    assert len(csv) == n_windows + 1 and csv[0].startswith("stamp_s,generation,n_window,robustness_per_s")
    assert float(csv[-1].split(",")[0]) == pytest.approx((N - 1) * SYSTEM.dt, abs=1e-9)
    # independent references (test/independent_fd.py: mj_step, the arm's law rewritten, centred FD, numpy QR):
    # the cumulative spectrum over all used states, and the last window's L_λ (log|det| identity)
    model = mujoco.MjModel.from_xml_path(str(ref.MANIPULATOR_XML))
    ctrl_fn = ref.manipulator_ctrl_fn(model)
    jac = ref.jacobians(model, [(x[:2], x[2:], np.zeros(0)) for x in run_states[TRANSIENT:]], ctrl_fn, 1)
    cumulative, _ = ref.qr_spectrum(jac, SYSTEM.dt)
    np.testing.assert_allclose(result["final_cumulative"], cumulative, rtol=1e-6, atol=1e-6)
    _, last_window = ref.qr_spectrum(jac[-WINDOW:], SYSTEM.dt)
    assert result["final_robustness"] == pytest.approx(last_window, rel=1e-6)
    assert result["robustness"][-1] < 0  # the default PD-controlled arm is contracting


def test_bag_reads_the_joint_states_topic_it_is_given_and_can_skip_the_figure(tmp_path, run_states, capsys):
    """``--joint-states`` names the recording's topic (the default /joint_states is then a one-line error
    naming the topics there); ``--no-figure`` writes the CSV and JSON only, with the same numbers."""
    bag.write_bag(tmp_path / "run", records(run_states, topic="/arm/joint_states"))
    assert main(["bag", str(tmp_path / "run"), *ARGS, "--out", str(tmp_path / "default")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no topic /joint_states (topics: ['/arm/joint_states'])" in err
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "run"), *ARGS, "--joint-states", "/arm/joint_states", "--no-figure",
                 "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["spectrum.csv", "spectrum.json"]
    result = json.loads((out / "spectrum.json").read_text())
    assert result["windows"] == (N - TRANSIENT) // HOP and result["counters"]["accepted"] == N - TRANSIENT


def test_bag_counts_and_skips_bad_samples_like_the_monitor(tmp_path, run_states):
    names = list(LAYOUT.joint_names)
    faults = {150: [(names, [math.nan, 0.0], [0.0, 0.0])],   # non-finite
              200: [(names + ["q3"], [0, 0, 0], [0, 0, 0])],  # extra joint
              250: [(names, [0.0, 0.0], [])],                  # no velocity
              300: [([], [], [])]}                             # empty
    recs = records(run_states, faults=faults)
    recs = [r for r in recs if r[2] != 400 * DT_NS]  # one lost message: a stamp gap of 2 periods
    bag.write_bag(tmp_path / "run", recs)
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "run"), *ARGS, "--out", str(out), "--json"]) == 0
    result = json.loads((out / "spectrum.json").read_text())
    c = result["counters"]
    assert (c["rejected_non_finite"], c["rejected_names"], c["rejected_no_velocity"], c["rejected_empty"]) == (1, 1, 1, 1)
    assert c["restart_stamp_gap"] == 1 and c["received"] == N - 1 + 4
    # 100 transient, stamps 100-399 -> 6 blocks; the gap at 401 restarts: 100 transient again,
    # then stamps 501-699 -> 3 blocks and 49 states filling
    assert c["accepted"] == 300 + 199 and result["windows"] == 6 + 3 and c["filling"] == 49
    assert result["generations"] == [0] * 6 + [1] * 3
    assert all(np.isfinite(result["exponents"]).ravel())


def _error(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_missing_topic_is_a_one_line_error(tmp_path, run_states, capsys):
    bag.write_bag(tmp_path / "run", records(run_states[:10], topic="/other"))
    assert "no topic /joint_states" in _error(capsys, ["bag", str(tmp_path / "run"), *ARGS])


def test_wrong_joint_names_are_a_one_line_error(tmp_path, run_states, capsys):
    bag.write_bag(tmp_path / "run", records(run_states[:300], names=("shoulder", "elbow")))
    err = _error(capsys, ["bag", str(tmp_path / "run"), *ARGS])
    assert "expected ['q1', 'q2']" in err and "received ['elbow', 'shoulder']" in err  # last message's order


def test_missing_path_and_too_short_run_are_errors(tmp_path, run_states, capsys):
    assert "no such file" in _error(capsys, ["bag", str(tmp_path / "nothing"), *ARGS])
    bag.write_bag(tmp_path / "short", records(run_states[:120]))
    assert "no complete window" in _error(capsys, ["bag", str(tmp_path / "short"), *ARGS])


@pytest.mark.parametrize("storage, suffix", [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_truncated_recording_exits_2_without_traceback(tmp_path, run_states, storage, suffix):
    bag.write_bag(tmp_path / "run", records(run_states), storage=storage)
    data = next((tmp_path / "run").glob(f"*{suffix}"))
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 3])
    lyap = pathlib.Path(sys.executable).parent / "lyap"
    proc = subprocess.run([str(lyap), "bag", str(data), *ARGS, "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "cannot read recording" in proc.stderr


# --- agreement with the live monitor (over DDS) ---------------------------------

def _float_array(msg):
    t = bag.TYPESTORE.types
    layout = t["std_msgs/msg/MultiArrayLayout"](
        dim=[t["std_msgs/msg/MultiArrayDimension"](label=d.label, size=d.size, stride=d.stride)
             for d in msg.layout.dim], data_offset=msg.layout.data_offset)
    return t["std_msgs/msg/Float64MultiArray"](layout=layout, data=np.asarray(msg.data, np.float64))


def _header(msg):
    t = bag.TYPESTORE.types
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=msg.stamp.sec,
                                                                            nanosec=msg.stamp.nanosec),
                                    frame_id=msg.frame_id)


@pytest.mark.ros
def test_offline_spectrum_equals_the_live_monitor_window_by_window(tmp_path):
    """simulator + monitor over DDS, recorded by a test subscriber with rosbags; ``lyap bag`` agrees to 1e-9."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, Header
    from std_srvs.srv import Trigger

    from ros_harness import NodeProcess, Probe, private_domain
    private_domain()
    params = dict(robot="manipulator", backend="fd", param_source="own", window=WINDOW, hop=HOP,
                  transient=TRANSIENT)
    monitor = NodeProcess("monitor", params=params)
    probe = Probe()
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    joint_states = probe.collect(JointState, "/joint_states", reliable)
    spectra = probe.collect(Float64MultiArray, "/monitor/spectrum", reliable)
    stamps = probe.collect(Header, "/monitor/window_stamp", reliable)
    simulator = None
    try:
        monitor.wait_for_log("ready", 300.0)
        # a quarter of real time: at load 7 a 1 kHz stream lost messages in this process's recorder
        # (the stamps are simulation time, so the windows are the same)
        simulator = NodeProcess("simulator", params=dict(robot="manipulator", backend="mujoco", rate_hz=250.0))
        probe.wait_for(lambda: len(spectra) >= 2, 120.0, "live windows")
        # the simulator's reset sends the stamps back: the monitor starts a new run while this
        # recorder is certainly matched, so the recording holds that run from its first state
        assert probe.call(Trigger, "/simulator/reset", Trigger.Request()).success
        probe.wait_for(lambda: len(stamps) >= 2 and stamps[-1].frame_id.startswith("generation=1 ")
                       and sum(h.frame_id == stamps[-1].frame_id for h in list(stamps)) >= 8, 60.0,
                       "8 live windows after the reset")
        assert simulator.stop() == 0

        def ns(h):
            return h.stamp.sec * 10**9 + h.stamp.nanosec
        # (reliable) the recording holds every state up to the last window the probe has, and each window both parts
        probe.wait_for(lambda: len(spectra) == len(stamps) and ns(joint_states[-1].header) >= ns(stamps[-1]), 10.0,
                       "the recording complete up to the last live window")
    finally:
        probe.close()
        if simulator is not None:
            simulator.stop()
        assert monitor.stop() == 0, monitor.log()
    n = min(len(spectra), len(stamps))
    live = [(int(h.stamp.sec) * 10**9 + h.stamp.nanosec, h.frame_id, np.asarray(s.data))
            for h, s in zip(stamps[:n], spectra[:n])]
    gen_label = live[-1][1]
    first_ns = int(gen_label.split("first_stamp_ns=")[1])
    # the recording: every JointState from where the monitor's run began, plus its outputs of that run
    js_ns = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in joint_states]
    reset_at = max(i for i in range(1, len(js_ns)) if js_ns[i] < js_ns[i - 1])
    recs = [("/joint_states", bag.JOINT_STATE, ns, bag.joint_state_message(ns, m.name, list(m.position),
                                                                           list(m.velocity), list(m.effort)))
            for m, ns in zip(joint_states[reset_at:], js_ns[reset_at:]) if ns >= first_ns]
    for h, s in ((h, s) for h, s in zip(stamps[:n], spectra[:n]) if h.frame_id == gen_label):
        ns = h.stamp.sec * 10**9 + h.stamp.nanosec
        recs.append(("/monitor/window_stamp", "std_msgs/msg/Header", ns, _header(h)))
        recs.append(("/monitor/spectrum", "std_msgs/msg/Float64MultiArray", ns, _float_array(s)))
    recs.sort(key=lambda r: r[2])  # stable: JointStates before the window they close
    bag.write_bag(tmp_path / "run", recs, storage="mcap")
    # the live windows, read back from the recording
    topics = {"/monitor/window_stamp": "std_msgs/msg/Header", "/monitor/spectrum": "std_msgs/msg/Float64MultiArray"}
    recorded = [(t, bag.TYPESTORE.deserialize_cdr(p, topics[t]))
                for t, p in bag.payloads(bag.resolve(tmp_path / "run"), topics)]
    heads = [m for t, m in recorded if t == "/monitor/window_stamp"]
    values = [m.data for t, m in recorded if t == "/monitor/spectrum"]
    live = [(int(h.stamp.sec) * 10**9 + h.stamp.nanosec, h.frame_id, np.asarray(v)) for h, v in zip(heads, values)]
    live = [w for w in live if w[1] == gen_label]
    offline = bag.analyze(tmp_path / "run", SYSTEM, theta=SYSTEM.params,
                          settings=MonitorSettings(window=WINDOW, hop=HOP, transient=TRANSIENT, backend="fd"))
    by_stamp = {int(s): (g, e) for s, g, e in zip(offline.stamps_ns, offline.generations, offline.exponents)}
    compared = 0
    for stamp, _, exps in live:
        if by_stamp.get(stamp, (1,))[0] != 0:  # the recording lost a message the monitor had:
            break                               # the offline run restarted, its windows moved
        offline_exps = by_stamp[stamp][1]
        np.testing.assert_allclose(offline_exps, exps, rtol=0, atol=1e-9)
        compared += 1
    print(f"\nlive vs offline: {compared} windows agree to 1e-9 (max |diff| "
          f"{max(np.abs(by_stamp[s][1] - e).max() for s, _, e in live[:compared]):.2e} 1/s)")
    assert compared >= 5


@pytest.mark.ros
@pytest.mark.parametrize("storage, reliable", [("sqlite3", True), ("mcap", False)])
def test_recorder_node_writes_a_bag_that_lyap_bag_reads(tmp_path, storage, reliable):
    """simulator -> recorder process (raw CDR into rosbags' Writer) -> ``lyap bag``: no sample rejected;
    the recorder subscribes with the reliability its ``reliable`` parameter asks for."""
    from rclpy.qos import ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import JointState

    from ros_harness import NodeProcess, Probe, private_domain
    private_domain()
    out = tmp_path / "rec"
    recorder = NodeProcess("recorder", params=dict(path=str(out), storage=storage, topics=["/joint_states"],
                                                   monitor_outputs=False, reliable=reliable))
    probe = Probe()
    simulator = None
    try:
        recorder.wait_for_log("ready", 60.0)
        def subscribers():
            return [i for i in probe.node.get_subscriptions_info_by_topic("/joint_states") if i.node_name == "recorder"]
        probe.wait_for(subscribers, 20.0, "the recorder's subscription discovered")
        assert [i.qos_profile.reliability for i in subscribers()] == [
            ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT], subscribers()
        latest = []
        probe.subscribe(JointState, "/joint_states", lambda m: latest.append(
            m.header.stamp.sec + m.header.stamp.nanosec * 1e-9), qos_profile_sensor_data)
        simulator = NodeProcess("simulator", params=dict(robot="manipulator", backend="mujoco"))
        simulator.wait_for_log("ready", 120.0)
        # the recorder's own match with the simulator may come later than the probe's (discovery under
        # load): from its first message on, ≥ 1000 steps however slowly a loaded machine runs the simulator
        recorder.wait_for_log("first message on /joint_states", 60.0)
        # (3 s of 1 ms steps: ≥ 1000 of them reach a best-effort recorder that loses up to 2 in 3; seen: 895 after
        # what the whole seconds of the stamps made 1.1 s)
        first = latest[-1] if latest else 0.0
        probe.wait_for(lambda: latest and latest[-1] >= first + 3.0, 120.0, "3 s of simulation time recorded")
        assert simulator.stop() == 0
    finally:
        probe.close()
        if simulator is not None:
            simulator.stop()
        assert recorder.stop() == 0, recorder.log()
    assert "closed:" in recorder.log()
    try:
        result = bag.analyze(out, SYSTEM, theta=SYSTEM.params,
                             settings=MonitorSettings(window=WINDOW, hop=HOP, transient=TRANSIENT, backend="fd"))
    except bag.BagError as exc:  # (seen once, mcap + best effort: an empty bag; the log says what was counted)
        pytest.fail(f"{exc}\nrecorder log:\n{recorder.log()[-2000:]}\nsimulator log:\n{simulator.log()[-1000:]}")
    c = result.counters
    assert c["received"] >= 1000 and len(result.stamps_ns) >= (c["received"] - TRANSIENT) // HOP - 1
    assert sum(v for k, v in c.items() if k.startswith("rejected_")) == 0
    assert np.isfinite(result.exponents).all()


def test_recorder_refuses_an_existing_path(tmp_path):
    proc = subprocess.run([str(pathlib.Path(sys.executable).parent / "recorder"), "--ros-args", "-p",
                           f"path:={tmp_path}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "exists" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


# --- any MJCF under a joint-PD spec -------------------------------------------

PENDULUM_XML = """
<mujoco><option timestep="0.001" gravity="0 0 0" integrator="Euler"/>
  <worldbody><body name="arm"><joint name="hinge" type="hinge" axis="0 0 1"/>
    <inertial pos="0.5 0 0" mass="1" diaginertia="0.01 0.01 0.01"/></body></worldbody>
  <actuator><motor joint="hinge" gear="2"/></actuator>
</mujoco>"""


def test_model_and_controller_spec_give_the_exact_linear_spectrum(tmp_path):
    """A hinge (I = 0.26 kg m²) under PD without gravity is linear: the exponents are
    log|eig(A)|/h of MuJoCo's semi-implicit Euler map A, and their sum is log(1 − h kd/I)/h."""
    (tmp_path / "arm.xml").write_text(PENDULUM_XML)
    (tmp_path / "pd.yaml").write_text("joints: [hinge]\nposture: [0.3]\nkp: [20.0]\nkd: [5.0]\n")
    rng = np.random.default_rng(0)
    recs = [("/joint_states", bag.JOINT_STATE, k * 10**6,
             bag.joint_state_message(k * 10**6, ["hinge"], [rng.normal()], [rng.normal()])) for k in range(4000)]
    bag.write_bag(tmp_path / "run", recs)
    out = tmp_path / "out"
    assert main(["bag", str(tmp_path / "run"), "--model", str(tmp_path / "arm.xml"), "--controller",
                 str(tmp_path / "pd.yaml"), "--window", "1000", "--hop", "500", "--transient", "0",
                 "--out", str(out)]) == 0
    result = json.loads((out / "spectrum.json").read_text())
    h, inertia, kp, kd = 1e-3, 0.26, 20.0, 5.0
    a = np.array([[1 - h * h * kp / inertia, h * (1 - h * kd / inertia)], [-h * kp / inertia, 1 - h * kd / inertia]])
    exact = np.sort(np.log(np.abs(np.linalg.eigvals(a))))[::-1] / h
    assert result["final_robustness"] == pytest.approx(np.log(1 - h * kd / inertia) / h, rel=1e-6)
    # the carried QR basis has converged after 3 s (gap λ1 − λ2 ≈ 8.2 1/s)
    np.testing.assert_allclose(result["final_window_exponents"], exact, rtol=1e-6)


def test_model_without_matching_joint_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "arm.xml").write_text(PENDULUM_XML)
    (tmp_path / "pd.yaml").write_text("joints: [elbow]\nposture: [0]\nkp: [1]\nkd: [1]\n")
    bag.write_bag(tmp_path / "run", records(np.zeros((5, 4))))
    err = _error(capsys, ["bag", str(tmp_path / "run"), "--model", str(tmp_path / "arm.xml"),
                          "--controller", str(tmp_path / "pd.yaml")])
    assert "has no joint 'elbow'" in err


@pytest.mark.parametrize("extra, fragment", [
    ("substeps: two\n", "'substeps' must be a positive integer; got 'two'"),
    ("base_body: arm\n", "base_body 'arm' is not a body with a free joint"),
])
def test_bad_controller_spec_value_is_a_one_line_error(tmp_path, capsys, extra, fragment):
    (tmp_path / "arm.xml").write_text(PENDULUM_XML)
    (tmp_path / "pd.yaml").write_text("joints: [hinge]\nposture: [0]\nkp: [1]\nkd: [1]\n" + extra)
    bag.write_bag(tmp_path / "run", records(np.zeros((5, 4))))
    err = _error(capsys, ["bag", str(tmp_path / "run"), "--model", str(tmp_path / "arm.xml"),
                          "--controller", str(tmp_path / "pd.yaml")])
    assert fragment in err


def test_sample_fraction_and_max_cpu_are_reproducible_offline(tmp_path, run_states, capsys):
    """``--sample-fraction F --seed S`` twice: the same rows bit for bit; ``--max-cpu`` prints the F that
    reproduces it; at ``--sample-fraction 1`` the rows are the default run's."""
    bag.write_bag(tmp_path / "run", records(run_states))

    def run(*extra, out):
        assert main(["bag", str(tmp_path / "run"), *ARGS, "--out", str(tmp_path / out), "--no-figure",
                     *extra]) == 0
        return json.loads((tmp_path / out / "spectrum.json").read_text())
    default, whole = run(out="a"), run("--sample-fraction", "1", out="b")
    assert default["robustness"] == whole["robustness"] and default["exponents"] == whole["exponents"]
    assert all(se == 0.0 for se in whole["robustness_stderr"])
    first, second = (run("--sample-fraction", "0.3", "--seed", "5", out=o) for o in ("c", "d"))
    assert first["robustness"] == second["robustness"] and first["robustness_stderr"] == second["robustness_stderr"]
    other = run("--sample-fraction", "0.3", "--seed", "6", out="e")
    assert other["robustness"] != first["robustness"]
    full = np.asarray(default["robustness"])[np.asarray(default["n_window"]) >= WINDOW]
    sampled = np.asarray(first["robustness"])[np.asarray(first["n_window"]) >= WINDOW]
    stderr = np.asarray(first["robustness_stderr"])[np.asarray(first["n_window"]) >= WINDOW]
    assert sampled.size == full.size > 0 and np.all(stderr > 0)
    assert np.all(np.abs(sampled - full) <= 5 * stderr)
    assert all(f == pytest.approx(0.3) for f, n in zip(first["sampled_fraction"], first["n_window"]) if n >= WINDOW)
    capsys.readouterr()
    chosen = run("--max-cpu", "1e-6", out="f")  # far too little for every Jacobian: the fewest states
    printed = capsys.readouterr().out
    assert "subsampled: 2 of 50 states per block" in printed, printed
    fraction = f"{chosen['block_sampled_fraction']:.6g}"
    assert f"--sample-fraction {fraction} --seed 0" in printed
    again = run("--sample-fraction", fraction, out="g")
    assert again["robustness"] == chosen["robustness"]
    assert main(["bag", str(tmp_path / "run"), *ARGS, "--max-cpu", "0.5", "--sample-fraction", "0.5"]) == 2
    assert "either --max-cpu or --sample-fraction" in capsys.readouterr().err


@pytest.mark.ros
def test_subsampled_live_estimates_equal_lyap_bag_bit_for_bit(tmp_path, run_states):
    """A monitor told to compute 30 % of each block (seed 11) and ``lyap bag --sample-fraction 0.3 --seed 11``
    on the same states publish the same L_λ and standard errors, bit for bit."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from ros_harness import NodeProcess, Probe, private_domain
    private_domain()
    settings = MonitorSettings(window=WINDOW, hop=HOP, transient=TRANSIENT, backend="fd", sample_fraction=0.3,
                               seed=11)
    monitor = NodeProcess("monitor", params=dict(
        robot="manipulator", backend="fd", param_source="own", window=WINDOW, hop=HOP, transient=TRANSIENT,
        sample_fraction=0.3, seed=11, max_latency_s=600.0))
    probe = Probe()
    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    values = probe.collect(Float64, "/monitor/robustness", reliable)
    errors = probe.collect(Float64, "/monitor/robustness_stderr", reliable)
    diagnostics = probe.collect(DiagnosticArray, "/diagnostics")
    pub = probe.publisher(JointState, "/joint_states", reliable)
    expected = (N - TRANSIENT - WINDOW) // HOP + 1

    def counters() -> dict:
        found = [s for m in list(diagnostics) for s in m.status if s.name == "lyap_monitor: manipulator"]
        return {kv.key: kv.value for kv in found[-1].values} if found else {}
    try:
        monitor.wait_for_log("ready", 300.0)
        probe.wait_for(lambda: pub.get_subscription_count() >= 1, 20.0, "monitor subscription")
        # the monitor's reader matched too (over best effort a state sent before would be lost): an empty
        # JointState, which only counts a rejection, until the monitor reports one
        deadline = time.monotonic() + 30.0
        while counters().get("rejected_empty", "0") == "0":
            assert time.monotonic() < deadline, f"the monitor counted no message\n{monitor.log()[-2000:]}"
            pub.publish(JointState())
            probe.wait_for(lambda: counters(), 5.0, "monitor diagnostics")
            time.sleep(0.2)
        for k, x in enumerate(run_states):
            pos, vel = message_fields.joint_fields(x, LAYOUT)
            msg = JointState(name=list(LAYOUT.joint_names), position=list(pos), velocity=list(vel))
            msg.header.stamp.sec, msg.header.stamp.nanosec = message_fields.ns_to_stamp(k * DT_NS)
            pub.publish(msg)
            time.sleep(1 / 250)
        probe.wait_for(lambda: len(values) >= expected and len(errors) >= expected, 60.0, "live windows")
        # every state taken in, the worker's queue empty, and the windows it says it published all here

        def done(c) -> bool:
            return (int(c["samples_received"]) - int(c["rejected_empty"]) == N and c["backlog_blocks"] == "0"
                    and int(c["windows_published"]) == len(values) == len(errors))
        probe.wait_for(lambda: done(counters()), 10.0, "the monitor done with the run")
    finally:
        probe.close()
        assert monitor.stop() == 0, monitor.log()
    assert len(values) == len(errors) == expected, (len(values), expected, monitor.log()[-2000:])
    bag.write_bag(tmp_path / "run", [(t, m, ns, msg) for t, m, ns, msg in records(run_states)])
    offline = bag.analyze(tmp_path / "run", SYSTEM, theta=SYSTEM.params, settings=settings)
    complete = offline.n_window >= WINDOW
    assert np.all(offline.sampled_fraction[complete] < 1) and not offline.has_spectrum.any()
    np.testing.assert_array_equal([m.data for m in values], offline.robustness[complete])
    np.testing.assert_array_equal([m.data for m in errors], offline.robustness_stderr[complete])
    print(f"\nlive vs offline at 30 %: {expected} windows equal bit for bit "
          f"(L_lambda {values[-1].data:.6g} ± {errors[-1].data:.3g} 1/s)")

def test_bag_progress_counts_every_message_of_the_recording(tmp_path, run_states, capsys):
    """`bag.analyze`'s progress callback sees each message once; the total comes from the recording's metadata."""
    bag.write_bag(tmp_path / "run", records(run_states))
    topics = ["/joint_states", "/odom"]
    assert bag.message_count(tmp_path / "run", topics) == N
    assert bag.message_count(tmp_path / "nothing-here", topics) is None  # `analyze` reports why
    seen = []
    result = bag.analyze(tmp_path / "run", SYSTEM, theta=SYSTEM.params, progress=seen.append,
                         settings=MonitorSettings(window=WINDOW, hop=HOP, transient=TRANSIENT, backend="fd"))
    assert sum(seen) == N == result.counters["received"] and len(seen) == len(result.stamps_ns) + 1
    assert main(["bag", str(tmp_path / "run"), *ARGS, "--out", str(tmp_path / "out"), "--no-figure"]) == 0
    assert f"lyap bag: reading {N}/{N} messages in " in capsys.readouterr().err


def test_figure_draws_a_constant_series_flat():
    """A window L_λ constant up to rounding gets an axis wider than its spread by the floor; real variation keeps autoscale."""
    from lyap_monitor.cli import bag as cli_bag
    n = 6
    constant = -1444.41366638 + np.array([0.0, 4e-10, 1e-10, 3e-10, 0.0, 2e-10])  # the tenth-digit "swing"
    exponents = np.column_stack([np.full(n, -2.0), np.full(n, -3.0)])
    result = bag.Analysis(stamps_ns=np.arange(n) * 100_000_000, generations=np.zeros(n, int), exponents=exponents,
                          robustness=constant, cumulative=exponents, n_window=np.full(n, 1000), counters={},
                          non_finite_jacobians=0, model_residual=np.zeros(n), robustness_stderr=np.zeros(n),
                          sampled_fraction=np.ones(n), has_spectrum=np.ones(n, bool), block_fraction=1.0)
    fig = cli_bag.draw(result, "constant")
    try:
        lo, hi = fig.axes[1].get_ylim()
        floor = cli_bag.FLAT_RELATIVE * 1444.41366638
        assert lo <= constant.min() - 0.99 * floor and hi >= constant.max() + 0.99 * floor, (lo, hi)
        assert hi - lo >= 2 * 0.99 * floor > 1e6 * np.ptp(constant)
    finally:
        import matplotlib.pyplot as plt
        plt.close(fig)
    assert cli_bag.flat_limits(np.zeros(3)) == (-cli_bag.FLAT_ABSOLUTE, cli_bag.FLAT_ABSOLUTE)
    varying = np.array([-17.25, -34.69, -0.17])
    assert cli_bag.flat_limits(varying) is None  # a real change keeps matplotlib's range
    assert cli_bag.flat_limits([np.nan, np.inf]) is None
