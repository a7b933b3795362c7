import sys

from edgemocap.cli import main

sys.exit(main())
