import sys

from kittiodom.app.cli import main

sys.exit(main())
