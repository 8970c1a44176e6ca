"""Which Mitsuba variant renders here: the JIT variants probed in child processes, the choice made from their verdicts.

A JIT variant that cannot start (no GPU, an LLVM that crashes drjit) may kill the process
that tries it, so each is first tried in a child process (`start_variant_probes`, the one
place a probe starts). The probes of all candidates run at once; their verdicts are kept
per process, and `settle_variant_probes` returns them as a `VariantVerdicts`, a frozen value
that a driver hands to its renderer processes as an argument (synthgen render's pool
initializer, the trainer's online workers): a renderer given verdicts does not probe again.

$SYNTHGEN_MITSUBA_VARIANT (VARIANT_ENV), a user's setting, names the variant to use instead of
the automatic choice. Mitsuba is imported inside functions only, never when this module is.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass

from synthgen.render.base import RenderError

__all__ = [
    "AUTO_VARIANTS",
    "VARIANT_ENV",
    "VariantVerdict",
    "VariantVerdicts",
    "choose_variant",
    "probes_settled",
    "settle_variant_probes",
    "start_variant_probes",
]

VARIANT_ENV = "SYNTHGEN_MITSUBA_VARIANT"
AUTO_VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")  # tried in this order
_PROBE_TIMEOUT_S = 180
_PROBE_CODE = (
    "import mitsuba as mi; mi.set_variant({variant!r}); "
    "s = mi.load_dict({{'type': 'scene', 'integrator': {{'type': 'path'}}, 'shape': {{'type': 'sphere'}}, "
    "'sensor': {{'type': 'perspective', 'film': {{'type': 'hdrfilm', 'width': 4, 'height': 4}}}}}}); "
    "mi.render(s, spp=1).numpy(); print('variant-ok')"
)


@dataclass(frozen=True)
class VariantVerdict:
    """Whether a JIT variant rendered in its probe, and why not when it did not."""

    variant: str
    works: bool
    why: str = ""


@dataclass(frozen=True)
class VariantVerdicts:
    """The probe verdicts one process found, to hand to renderer processes (picklable)."""

    verdicts: tuple[VariantVerdict, ...] = ()

    def of(self, variant: str) -> VariantVerdict | None:
        """The verdict on `variant`, None when it was not probed."""
        return next((v for v in self.verdicts if v.variant == variant), None)


_probes: dict[str, subprocess.Popen | VariantVerdict] = {}  # this process's probes, running or judged


def start_variant_probes(variants: tuple[str, ...] = AUTO_VARIANTS, known: VariantVerdicts | None = None) -> None:
    """Start the probe of each JIT variant neither judged yet nor in `known`, in child processes, without waiting.

    Call it early (the render driver does, before it builds the sampler and the
    background library) and the verdicts are ready by the time a renderer needs them.
    """
    for variant in variants:
        if variant.startswith("scalar_") or variant in _probes or (known is not None and known.of(variant)):
            continue
        cmd = [sys.executable, "-c", _PROBE_CODE.format(variant=variant)]
        _probes[variant] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _probe_variant(variant: str) -> VariantVerdict:
    """Whether `variant` renders in a child process, and why not; cached per process."""
    start_variant_probes((variant,))
    probe = _probes[variant]
    if isinstance(probe, VariantVerdict):
        return probe
    try:
        stdout, stderr = probe.communicate(timeout=_PROBE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        probe.kill()
        probe.communicate()
        verdict = VariantVerdict(variant, False, f"probe timed out after {_PROBE_TIMEOUT_S} s")
    else:
        ok = probe.returncode == 0 and "variant-ok" in stdout
        tail = (stderr.strip().splitlines() or [""])[-1]
        verdict = VariantVerdict(variant, ok, "" if ok else f"probe exited with status {probe.returncode}: {tail}")
    _probes[variant] = verdict
    return verdict


def probes_settled() -> bool:
    """Whether no variant probe of this process is still running (none started counts as settled)."""
    return not any(isinstance(v, subprocess.Popen) for v in _probes.values())


def settle_variant_probes() -> VariantVerdicts:
    """Wait for the probes started so far; the verdicts of every variant this process probed."""
    return VariantVerdicts(tuple(_probe_variant(name) for name in sorted(_probes)))


def _verdict(variant: str, known: VariantVerdicts | None) -> VariantVerdict:
    """`known`'s verdict on `variant`, else this process's own probe of it."""
    given = known.of(variant) if known is not None else None
    return given if given is not None else _probe_variant(variant)


def choose_variant(requested: str | None = None, known: VariantVerdicts | None = None) -> str:
    """The Mitsuba variant to use: `requested`, else $SYNTHGEN_MITSUBA_VARIANT, else the
    first of AUTO_VARIANTS that renders (a GPU, then LLVM, then scalar).

    Args:
        requested: a variant name; None for the environment's or the automatic choice.
        known: verdicts another process found (settle_variant_probes there): the variants
            they judge are not probed again here.

    Raises:
        RenderError: when a variant asked for is not compiled into this Mitsuba or fails
            its probe.
    """
    import mitsuba as mi

    available = mi.variants()
    source = "argument" if requested else f"${VARIANT_ENV}"
    name = requested or os.environ.get(VARIANT_ENV) or None
    if name:
        if name not in available:
            raise RenderError(f"mitsuba: variant {name!r} ({source}) is not available (expected one of {available})")
        if not name.startswith("scalar_"):
            verdict = _verdict(name, known)
            if not verdict.works:
                raise RenderError(f"mitsuba: variant {name!r} ({source}) does not work here: {verdict.why}")
        return name
    start_variant_probes(tuple(v for v in AUTO_VARIANTS if v in available), known)  # all at once
    for variant in AUTO_VARIANTS:
        if variant in available and (variant.startswith("scalar_") or _verdict(variant, known).works):
            return variant
    raise RenderError(f"mitsuba: none of {AUTO_VARIANTS} works here (available: {available})")
