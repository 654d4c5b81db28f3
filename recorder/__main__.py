import sys

from recorder.record import main

sys.exit(main())
