"""The QA entry point for scripts: `from synthgen.qa import check_dataset`.

The checks themselves live in synthgen.inspect.qa; this name is the documented one.
"""

from __future__ import annotations

from synthgen.inspect.qa import CheckReport, check_dataset

__all__ = ["CheckReport", "check_dataset"]
