"""The QA entry point for scripts: `from synthgen.qa import check_dataset`.

check_dataset lives in synthgen.inspect.qa, which runs the checks of
synthgen.inspect.checks; this name is the documented one.
"""

from __future__ import annotations

from synthgen.inspect.checks.report import CheckReport
from synthgen.inspect.qa import check_dataset

__all__ = ["CheckReport", "check_dataset"]
