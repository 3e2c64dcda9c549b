import sys

from lyap_monitor.cli import main

sys.exit(main())
