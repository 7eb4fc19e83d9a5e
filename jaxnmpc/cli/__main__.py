import sys

from jaxnmpc.cli import main

sys.exit(main())
