"""``python -m controller.view``: the view process (see ``controller.view.process``)."""

from __future__ import annotations

import sys

from controller.view.process import main

sys.exit(main())
