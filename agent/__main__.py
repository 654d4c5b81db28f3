import sys

from agent.host import main

sys.exit(main())
