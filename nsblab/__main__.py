import sys

from nsblab.cli import console_main

sys.exit(console_main())
