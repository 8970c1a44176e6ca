"""`synthgen check` on a rendered dataset follows BOP's box of an instance with no visible pixel.

BOP's calc_gt_info writes bbox_obj = bbox_visib = [-1, -1, -1, -1] whenever px_count_visib is 0;
synthgen's writer does the same (synthgen/finish/annotate.py), and check recomputes it so.
"""

from __future__ import annotations

import json

import pytest
from test_qa import dataset, edit_member, first_key, read_samples, rendered  # noqa: F401 (fixtures)

from synthgen.qa import check_dataset

NO_BOX = [-1, -1, -1, -1]
REL = "shard-000000.tar"


def hide_instance_0(root, key, bbox_obj) -> None:
    """Make instance 0 of KEY fully occluded, consistently: empty mask_visib and its gt_info."""

    def empty(rles):
        height, width = rles["0"]["size"]
        rles["0"] = {"counts": [height * width], "size": [height, width]}
        return rles

    def info(infos):
        infos[0].update(px_count_visib=0, visib_fract=0.0, bbox_visib=NO_BOX, bbox_obj=bbox_obj(infos[0]))
        return infos

    edit_member(root, REL, key, "mask_visib.json", empty)
    edit_member(root, REL, key, "gt_info.json", info)


@pytest.mark.slow
def test_generated_instance_without_visible_pixels_passes_with_bop_no_box(dataset):  # noqa: F811
    key = first_key(dataset, REL)
    hide_instance_0(dataset, key, lambda info: NO_BOX)
    report = check_dataset(dataset)
    assert report.ok, report.text()


@pytest.mark.slow
def test_generated_instance_without_visible_pixels_fails_with_a_recomputed_box(dataset):  # noqa: F811
    key = first_key(dataset, REL)
    stored = json.loads(dict(read_samples(dataset / REL))[key][f"{key}.gt_info.json"])[0]["bbox_obj"]
    assert stored != NO_BOX  # the rendered instance is visible: a real box to keep
    hide_instance_0(dataset, key, lambda info: info["bbox_obj"])
    report = check_dataset(dataset)
    assert {(f.check, f.key, f.instance) for f in report.failures} == {("gt_info", key, 0)}, report.text()
    assert f"bbox_obj {stored} (recomputed: {NO_BOX})" in report.text()
