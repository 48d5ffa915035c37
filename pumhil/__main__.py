import sys

from pumhil.cli import main

sys.exit(main())
