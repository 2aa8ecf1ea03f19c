"""``python -m vtms_ecu``: the same as the ``vtms-ecu`` command."""

from __future__ import annotations

import sys

from vtms_ecu.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
