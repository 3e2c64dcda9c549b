"""The numerical core imports without ROS: only lyap_monitor.nodes may use rclpy and ROS messages."""
import json
import subprocess
import sys

# Each name is made unimportable (sys.modules[name] = None raises ImportError on import).
ROS_MODULES = ("rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "sensor_msgs", "nav_msgs",
               "diagnostic_msgs", "rosgraph_msgs", "std_srvs", "ament_index_python")

SCRIPT = f"""
import importlib, json, pkgutil, sys
for name in {ROS_MODULES!r}:
    sys.modules[name] = None
import lyap_monitor
core = sorted(m.name for m in pkgutil.walk_packages(lyap_monitor.__path__, "lyap_monitor.")
              if not (m.name == "lyap_monitor.nodes" or m.name.startswith("lyap_monitor.nodes."))
              and not m.name.endswith(".__main__"))
for name in core:
    importlib.import_module(name)
print(json.dumps(core))
"""


def test_every_core_module_imports_without_ros():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    core = json.loads(proc.stdout.strip().splitlines()[-1])
    # the walk found the core (a broken walk would pass vacuously)
    for name in ("lyap_monitor.samples", "lyap_monitor.bag", "lyap_monitor.message_fields",
                 "lyap_monitor.lyapunov", "lyap_monitor.jacobians", "lyap_monitor.systems.closed_loop",
                 "lyap_monitor.systems.robot_model", "lyap_monitor.residual",
                 "lyap_monitor.systems.spider", "lyap_monitor.cli.bag"):
        assert name in core, core


def test_the_check_fails_for_a_module_that_imports_ros():
    """The blocking works: a node module cannot be imported under it."""
    script = SCRIPT.split("import lyap_monitor")[0] + "import lyap_monitor.nodes.shutdown\n"
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "import of rclpy halted" in proc.stderr, proc.stderr


FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def _xla_flags_after_import(env_updates: dict) -> str:
    import os
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "LYAP_KEEP_XLA_FLAGS")}
    env.update(env_updates)
    code = "import os, lyap_monitor, jax; assert jax.config.jax_enable_x64; print(os.environ.get('XLA_FLAGS', ''))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""


def test_import_sets_the_documented_xla_flag_unless_the_user_chose():
    assert _xla_flags_after_import({}) == f"{FLAG}=false"
    assert _xla_flags_after_import({"XLA_FLAGS": f"{FLAG}=true"}) == f"{FLAG}=true"
    assert _xla_flags_after_import({"LYAP_KEEP_XLA_FLAGS": "1", "XLA_FLAGS": "--xla_dump_to=/tmp/x"}) \
        == "--xla_dump_to=/tmp/x"
