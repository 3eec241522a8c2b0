import sys

from macformer.cli import main

sys.exit(main())
