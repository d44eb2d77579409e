import sys

from nsblab.cli import main

sys.exit(main())
