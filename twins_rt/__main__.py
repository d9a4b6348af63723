import sys

from twins_rt.cli import main

sys.exit(main())
