"""What `synthgen check` found: the check names, one failure, the report of a dataset.

The checks themselves are the other modules of synthgen.inspect.checks, run in order by
synthgen.inspect.qa.check_dataset (public as `synthgen.qa.check_dataset`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["CHECKS", "CheckReport", "Failure"]

CHECKS = ("manifest", "checksum", "key_to_shard", "decode", "spec", "bounds", "in_view", "mask", "gt_info")


@dataclass(frozen=True)
class Failure:
    """One failed check.

    Attributes:
        shard: the shard's path relative to the dataset folder ("shard-000000.tar",
            "train/shard-000001.tar"), or None for a dataset-wide failure.
        key: the sample key, or None.
        instance: 0-based index of the instance in the sample's gt.json, or None.
        check: one of CHECKS.
        message: what is wrong and, where it helps, how to fix it.
    """

    shard: str | None
    key: str | None
    instance: int | None
    check: str
    message: str

    def line(self) -> str:
        """One human-readable line: `[check] shard key instance i: message`."""
        where = [w for w in (self.shard, self.key) if w]
        if self.instance is not None:
            where.append(f"instance {self.instance}")
        return f"[{self.check}] " + (" ".join(where) + ": " if where else "") + self.message


@dataclass
class CheckReport:
    """What `check_dataset` (synthgen.qa.check_dataset) found.

    Attributes:
        path: the dataset folder.
        failures: every failed check, in the order found.
        checked_samples: samples that went through the per-sample checks.
        checked_shards: shards listed in the manifest (checksum and key_to_shard cover all).
        total_samples: samples found in the readable shards.
        max_samples: the limit the per-sample checks ran under (None: all samples).
        not_applicable: check name -> why it does not apply (e.g. spec and bounds of a
            dataset without a scene config); these are not failures.
    """

    path: str
    failures: list[Failure] = field(default_factory=list)
    checked_samples: int = 0
    checked_shards: int = 0
    total_samples: int = 0
    max_samples: int | None = None
    not_applicable: dict[str, str] = field(default_factory=dict)

    @property
    def applied(self) -> list[str]:
        """The checks that ran: CHECKS less the not-applicable ones."""
        return [c for c in CHECKS if c not in self.not_applicable]

    def skip(self, check: str, why: str) -> None:
        """Mark a check not applicable to this dataset (not a failure), saying why."""
        if check not in CHECKS:
            raise ValueError(f"unknown check {check!r} (expected one of {', '.join(CHECKS)})")
        self.not_applicable.setdefault(check, why)

    @property
    def ok(self) -> bool:
        """True when no check failed."""
        return not self.failures

    @property
    def exit_code(self) -> int:
        """The exit status of `synthgen check`: 0 when ok, 1 otherwise."""
        return 0 if self.ok else 1

    def add(
        self, check: str, message: str, shard: str | None = None, key: str | None = None, instance: int | None = None
    ) -> None:
        """Record one failure (check must be one of CHECKS)."""
        if check not in CHECKS:
            raise ValueError(f"unknown check {check!r} (expected one of {', '.join(CHECKS)})")
        self.failures.append(Failure(shard, key, instance, check, message))

    def counts(self) -> dict[str, int]:
        """Failures per check name (only checks that failed)."""
        out: dict[str, int] = {}
        for f in self.failures:
            out[f.check] = out.get(f.check, 0) + 1
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (for `synthgen check --json`)."""
        return {
            "path": self.path,
            "ok": self.ok,
            "checked_samples": self.checked_samples,
            "checked_shards": self.checked_shards,
            "total_samples": self.total_samples,
            "max_samples": self.max_samples,
            "checks": self.applied,
            "not_applicable": dict(self.not_applicable),
            "failure_counts": self.counts(),
            "failures": [dataclasses.asdict(f) for f in self.failures],
        }

    def text(self, max_failures: int | None = 200) -> str:
        """Human-readable report: a summary line, then one line per failure (first `max_failures`)."""
        scope = f"{self.checked_samples} of {self.total_samples} samples in {self.checked_shards} shards"
        na = [f"  not applicable: {c} ({why})" for c, why in self.not_applicable.items()]
        if not self.failures:
            return "\n".join([f"{self.path}: OK ({scope} checked: {', '.join(self.applied)})", *na])
        counts = ", ".join(f"{c} {n}" for c, n in self.counts().items())
        lines = [f"{self.path}: FAILED, {len(self.failures)} failures ({counts}); {scope} checked", *na]
        shown = self.failures if max_failures is None else self.failures[:max_failures]
        lines += ["  " + f.line() for f in shown]
        if len(shown) < len(self.failures):
            lines.append(f"  ... {len(self.failures) - len(shown)} more (synthgen check --json lists all)")
        return "\n".join(lines)
