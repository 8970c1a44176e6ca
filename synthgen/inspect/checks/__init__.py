"""The checks of `synthgen check`, one module per job, run in order by
synthgen.inspect.qa.check_dataset (whose module docstring says what each check tests).

    report              CHECKS, Failure, CheckReport: what a run found
    manifest            `manifest`: dataset.json, its recorded config and hash, stray shards
    shards              one listed shard: its file, `checksum`, its samples, its record's keys
    key_layout          `key_to_shard` across shards: one shard per key, key_to_shard.json
    own_classes         a recorded config's classes: geometry and Eq. 3.12 bounds
    own_sample          one sample of synthgen's own dataset: decode .. gt_info against its config
    foreign_models      a foreign dataset's DIR/models and DIR/models_eval
    foreign_tolerance   how far another renderer's masks, counts and boxes may be from ours
    foreign_sample      one sample of a foreign dataset: decode .. gt_info against its models
    pixels              mask and box arithmetic both kinds of sample share
"""

from __future__ import annotations

__all__: list[str] = []
