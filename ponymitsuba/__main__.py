import sys

from ponymitsuba.cli import main

sys.exit(main())
