"""The README's main job: ``python -m lyap_monitor.demo`` (what ``scripts/demo.sh`` runs)."""
from __future__ import annotations

import re
import subprocess
import sys

from ros_harness import private_domain

LINE = re.compile(r"^spectrum \[1/s\] \[(?P<values>[^\]]*)\]  L_lambda (?P<sum>[-+0-9.e]+) 1/s  "
                  r"(?P<level>OK|WARN|ERROR|STALE): ", re.M)


def test_demo_prints_the_live_spectrum_and_stops_both_nodes():
    """Manipulator: 4 exponents per line, L_lambda their sum and negative, nodes exit 0."""
    domain = private_domain()
    proc = subprocess.run([sys.executable, "-m", "lyap_monitor.demo", "--duration", "8",
                           "--domain", str(domain)], capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = list(LINE.finditer(proc.stdout))
    assert len(lines) >= 3, proc.stdout[-2000:]
    for m in lines:
        values = [float(v) for v in m["values"].split(",")]
        assert len(values) == 4 and values == sorted(values, reverse=True)
        assert abs(sum(values) - float(m["sum"])) < 3e-3  # printed rounded to 1e-3
        assert float(m["sum"]) < 0
    assert lines[-1]["level"] == "OK"
    assert "exit status [0, 0]" in proc.stdout
