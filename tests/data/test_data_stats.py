from __future__ import annotations

from mhch.data.stats import dataset_stats


def test_clothing_table2_statistics(clothing) -> None:
    pooled = dataset_stats(clothing).parts["pooled"]
    assert (pooled.dialogues, pooled.transferable, pooled.normal, pooled.utterances) == (
        700,
        1321,
        5532,
        6853,
    )
    assert round(pooled.avg_utterances, 2) == 9.79
    assert pooled.satisfaction == {"unsatisfied": 0, "met": 0, "well_satisfied": 0}


def test_makeup2_table2_statistics(makeup2) -> None:
    stats = dataset_stats(makeup2)
    assert list(stats.parts) == ["eval", "test", "pooled"]
    pooled = stats.parts["pooled"]
    assert (pooled.dialogues, pooled.transferable, pooled.normal) == (708, 1634, 16732)
    assert pooled.satisfaction == {"unsatisfied": 236, "met": 236, "well_satisfied": 236}
    assert round(pooled.avg_utterances, 2) == 25.94
    assert stats.parts["eval"].to_dict()["avg_utterances"] == round(9151 / 354, 4)
