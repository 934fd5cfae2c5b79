"""python -m packcool_bag: the packcool-bag command."""

import sys

from packcool_bag.cli import main

sys.exit(main())
