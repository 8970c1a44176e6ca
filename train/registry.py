"""The trainer's methods by name: PPN, MARN and both end to end (e2e); further methods register here.

A method is a `train.method.MethodSpec` (how to configure and build it) and the `Method`
it builds (targets, loss terms, log fields, predict, checkpoint state). To add one, write its
module (or a subpackage, as train/ppn and train/marn) with a SPEC and add it to METHODS here;
train.run.loop, train.evaluation.evaluate and `python -m train NAME` then use it without changes.
RUN/run.json stores the method's name ("method") and its config ("method_config").
"""

from __future__ import annotations

from train.e2e import SPEC as E2E_SPEC
from train.marn.method import SPEC as MARN_SPEC
from train.method import Method, MethodContext, MethodSpec, Prediction, StepInfo
from train.ppn.method import SPEC as PPN_SPEC

__all__ = ["METHODS", "Method", "MethodContext", "MethodSpec", "Prediction", "StepInfo", "get_method"]

METHODS: dict[str, MethodSpec] = {spec.name: spec for spec in (PPN_SPEC, MARN_SPEC, E2E_SPEC)}


def get_method(name: str) -> MethodSpec:
    """The registered method called `name`.

    Raises:
        ValueError: an unknown name; the message lists the known ones.
    """
    try:
        return METHODS[name]
    except KeyError:
        known = ", ".join(sorted(METHODS))
        raise ValueError(
            f"unknown training method {name!r}; known methods: {known} (a new one registers in train/registry.py)"
        ) from None
