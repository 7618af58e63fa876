"""compare.md from constructed rows: tables, the claim check (true and false claims), the PNG."""

import copy
import os

import numpy as np
import pytest
from PIL import Image

from compose_jax.compare.report import FIG2_COLUMNS, check_claims, drops, write_report

COLUMNS = FIG2_COLUMNS


def _row(name, ap, occ, fps):
    """A row whose every column is `ap` (10°2cm: ap + 1), OccAug `occ`, speed `fps` at B = 1."""
    plain = {c: float(ap) for c in COLUMNS} | {"10°2cm": float(ap) + 1}
    occaug = {c: float(occ) for c in COLUMNS} | {"10°2cm": float(occ) + 1}
    budget = {"steps": 2, "batch_size": 2, "seed": 0, "num_frames": 2, "occlusion": 0.25}
    return {"system": name, "budget": budget, "plain": plain, "occaug": occaug,
            "speed": {"device": "cpu", "instances_per_s": {"1": fps, "24": 3 * fps}}}  # fmt: skip


@pytest.fixture
def paper_like():
    """Rows ordered as the paper says (every claim holds)."""
    return {
        "agpose": _row("agpose", 60, 45, 30.0),  # drop 25 %
        "oracle": _row("oracle", 90, 85, 30.0),
        "two_stage_separate": _row("two_stage_separate", 62, 50, 18.0),
        "two_stage_joint": _row("two_stage_joint", 65, 52, 20.0),
        "compose": _row("compose", 70, 60, 40.0),  # drop 14 %
    }


def _by_name(claims):
    return {c.name: c for c in claims}


def test_every_claim_holds_on_paper_like_rows(paper_like):
    claims = _by_name(check_claims(paper_like))
    assert len(claims) == 3 + 4
    for claim in claims.values():
        assert claim.holds is True, claim.sentence
        assert " holds here" in claim.sentence
    assert "oracle 91.0" in claims["oracle upper bound"].sentence
    assert "ComPose 40.0 FPS" in claims["Speed at batch 1"].sentence


def test_false_claims_are_reported_as_not_holding(paper_like):
    rows = copy.deepcopy(paper_like)
    rows["two_stage_joint"]["plain"]["10°2cm"] = 80.0  # above ComPose (71)
    rows["agpose"]["speed"]["instances_per_s"]["1"] = 50.0  # faster than ComPose
    rows["compose"]["occaug"]["5°5cm"] = 10.0  # ComPose drops 86 % on 5°5cm
    rows["two_stage_separate"]["plain"]["10°2cm"] = 95.0  # above the oracle
    claims = _by_name(check_claims(rows))
    for name in ("10°2cm accuracy", "Speed at batch 1", "OccAug drop 5°5cm", "oracle upper bound"):
        assert claims[name].holds is False, name
        assert "does not hold" in claims[name].sentence
    assert "Two-stage, joint 80.0" in claims["10°2cm accuracy"].sentence
    assert claims["OccAug drop 5°2cm"].holds is True  # the other columns still hold
    np.testing.assert_allclose(drops(rows["compose"])["5°5cm"], 100 * (70 - 10) / 70)


def test_missing_rows_are_not_measured(paper_like):
    rows = {k: v for k, v in paper_like.items() if k in ("compose", "two_stage_joint")}
    claims = _by_name(check_claims(rows))
    assert claims["oracle upper bound"].holds is None
    assert claims["10°2cm accuracy"].holds is None
    # the measured part of the chain is reported, still without a verdict on the claim
    assert "of the measured rows, ComPose > Two-stage, joint holds" in (
        claims["10°2cm accuracy"].sentence
    ), claims["10°2cm accuracy"].sentence
    wrong = copy.deepcopy(rows)
    wrong["compose"]["plain"]["10°2cm"] = 1.0
    sentence = _by_name(check_claims(wrong))["10°2cm accuracy"].sentence
    assert "ComPose > Two-stage, joint does not hold (ComPose 1.0" in sentence, sentence
    assert "not measured" in claims["OccAug drop 10°5cm"].sentence


def test_report_files(tmp_path, paper_like):
    rows = copy.deepcopy(paper_like)
    rows["agpose"]["plain"]["IoU25"] = None  # a NaN AP as JSON writes it
    text = write_report(rows, str(tmp_path))
    assert (tmp_path / "compare.md").read_text() == text
    lines = text.splitlines()
    fig2 = [ln for ln in lines if ln.startswith("| Two-stage, joint |")]
    assert fig2 and "66.0" in fig2[0] and "20.0" in fig2[0] and "60.0" in fig2[0]  # 3 x 20 at B=24
    assert "| AG-Pose | – |" in text  # the NaN IoU25
    assert "| AG-Pose (paper) | × | 48.8 | 58.8 | 68.5 | 80.8 |" in text
    assert "|  | Drop ↓ | 24.0% | 16.5% | 20.7% | 10.1% |" in text
    assert text.count("holds here") == 7
    png = tmp_path / "compare_fig2.png"
    assert os.path.getsize(png) > 5000
    with Image.open(png) as im:
        assert im.size[0] > 300 and im.size[1] > 200
