import sys

from clothreg.cli import main

sys.exit(main())
