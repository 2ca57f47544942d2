"""The counting rule of pick & place and stacking reaches every place that scores an episode."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import load_config, start_in_process

from ceeus_torchrl import evaluation
from ceeus_torchrl.evaluation import episodes as episodes_module


@pytest.mark.parametrize("counting", ["total", "consecutive"])
def test_the_counting_rule_reaches_the_episode_score(monkeypatch, counting):
    seen, score = [], episodes_module.episode_score

    def spy(success, scoring, **kwargs):
        seen.append((scoring, kwargs.get("counting")))
        return score(success, scoring, **kwargs)

    monkeypatch.setattr(episodes_module, "episode_score", spy)
    spec = load_config("zero_shot", "task=pick_and_place", "checkpoint=x", "num_objects=2",
                       f"task.counting={counting}").task_spec()
    assert spec.counting == counting
    worker = evaluation.EpisodeWorker({}, compile=False, matmul_dtype="float32", device="cpu",
                                      threads=1)
    episode = evaluation.Episode(evaluation.DO_NOTHING, evaluation.DO_NOTHING_METHOD,
                                 evaluation.DO_NOTHING, None, None, spec, 0, 0, 3)
    row = worker.play(episode)
    worker.close()
    assert seen == [("sustained", counting)] and row["counting"] == counting


def test_evaluate_names_the_rule_and_refuses_rows_of_another(tmp_path: Path):
    out = tmp_path / "ev"
    args = ("runs=[do_nothing]", "env=construction", "tasks=[stack]", "episodes=1",
            "episode_length=3", f"output_dir={out}")
    assert start_in_process("evaluate.py", *args) is None
    row = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
    assert row["counting"] == "total"
    assert "counting=total" in (out / "results.md").read_text()
    refused = start_in_process("evaluate.py", *args, "counting=consecutive")
    assert isinstance(refused, str) and "counting=total" in refused, refused
    # Rows of earlier versions record no rule: they were scored in a row.
    del row["counting"]
    (out / "episodes.jsonl").write_text(json.dumps(row) + "\n")
    refused = start_in_process("evaluate.py", *args)
    assert isinstance(refused, str) and "counting=consecutive" in refused, refused
