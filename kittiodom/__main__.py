import sys

from kittiodom.cli import main

sys.exit(main())
