import sys

from drnerf.cli import main

sys.exit(main())
