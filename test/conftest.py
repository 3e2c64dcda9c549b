"""Every test process and the processes it starts use a fresh compilation cache, never the user's; hypothesis
runs a fixed profile (``ci``, derandomized: the same examples every run, so a failure found once is found again)
unless ``HYPOTHESIS_PROFILE`` names another (``explore``: random examples, kept in test/.hypothesis)."""
import os
import pathlib
import tempfile

from hypothesis import settings
from hypothesis.database import DirectoryBasedExampleDatabase

os.environ["LYAP_MONITOR_COMPILE_CACHE"] = tempfile.mkdtemp(prefix="lyap-test-jax-cache-")

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True,
                          database=DirectoryBasedExampleDatabase(pathlib.Path(__file__).parent / ".hypothesis"))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
