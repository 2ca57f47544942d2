"""Zero-shot evaluation: fixed episodes of every task for any model, the player, and the
paper's tables and curves.

Episode ``e`` of an evaluation with seed ``s`` seeds the env and the planner
with ``s + e``, so every checkpoint and every method plays the same start
states and goals, and an episode scores the same wherever it runs.
"""

from __future__ import annotations

from ceeus_torchrl.evaluation.episodes import (
    DO_NOTHING,
    DO_NOTHING_METHOD,
    GROUND_TRUTH,
    GROUND_TRUTH_METHOD,
    MODEL_FREE_RUNS,
    Episode,
    EpisodeWorker,
    TaskSpec,
    append_result,
    describe_run,
    episodes_for,
    mean_stderr,
    parse_task,
    read_results,
    result_identity,
    settings_fingerprint,
    task_planner,
)
from ceeus_torchrl.evaluation.summary import (
    COUNTING_RULES,
    final_entries,
    interaction_history,
    interaction_summary,
    interaction_table,
    markdown_table,
    plot_curves,
    plot_interaction,
    summarise,
)

__all__ = [
    "COUNTING_RULES",
    "DO_NOTHING",
    "DO_NOTHING_METHOD",
    "GROUND_TRUTH",
    "GROUND_TRUTH_METHOD",
    "MODEL_FREE_RUNS",
    "Episode",
    "EpisodeWorker",
    "TaskSpec",
    "append_result",
    "describe_run",
    "episodes_for",
    "final_entries",
    "interaction_history",
    "interaction_summary",
    "interaction_table",
    "markdown_table",
    "mean_stderr",
    "parse_task",
    "plot_curves",
    "plot_interaction",
    "read_results",
    "result_identity",
    "settings_fingerprint",
    "summarise",
    "task_planner",
]
