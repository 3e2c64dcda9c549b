"""Every test process and the processes it starts use a fresh compilation cache, never the user's."""
import os
import tempfile

os.environ["LYAP_MONITOR_COMPILE_CACHE"] = tempfile.mkdtemp(prefix="lyap-test-jax-cache-")
