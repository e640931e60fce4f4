"""Offline scorer for trajectory (submission) files, in NumPy float64 (not jittable).

This is the only module that reads submission JSON: `[{instr_id: str, trajectory:
[[viewpoint_id, heading_radians, elevation_radians], ...]}]`, the format the official R2R
evaluation (Matterport3DSimulator `tasks/R2R/eval.py`) reads. Scores follow that evaluation and
the R4R reference code (nDTW, SDTW, CLS) with the definitions written in `egp_jax.evaluation.metrics`;
distances are the World's exact float64 shortest-path tables.

Validation rejects what the official evaluation rejects (a trajectory that does not start at the
episode's start, a move between distinct viewpoints that are not adjacent, an unknown viewpoint,
a missing instr_id) and, where the official code silently skips, also a repeated instr_id and an
instr_id that is not in the episodes. What is scored is what the official evaluation scores: on
R2R `<path_id>_0..2` of every path, so the fourth instruction of one real val_seen path is
ignored (checked if submitted, and counted in `num_ignored`); on R4R every instruction;
`all_instructions` scores every episode of the file instead (real val_seen: 1,021 rather than
1,020). Each trajectory step must be a `[viewpoint_id, heading, elevation]` triple as the
format says.
"""
from __future__ import annotations

import json
import math
import pathlib
from typing import Any, Sequence

import numpy as np

from egp_jax import fileio
from egp_jax.env.episodes import (
    EpisodeSet,
    instr_ids_of,
    load_r2r_entries,
    officially_scored,
    resolve_path,
    validate_entries,
)
from egp_jax.env.world import World, load_world
from egp_jax.errors import DataError, SubmissionError, read_json
from egp_jax.evaluation.metrics import SUCCESS_DISTANCE

__all__ = [
    "check_submission", "read_submission", "score_cli", "score_episode", "score_submission", "summarize_scores",
    "trajectory_ids", "validate_submission", "write_submission",
]

_MAX_LISTED = 10  # instr_ids quoted in an error message


def _listing(items: Sequence[str]) -> str:
    shown = ", ".join(repr(x) for x in items[:_MAX_LISTED])
    return shown + (f", ... ({len(items) - _MAX_LISTED} more)" if len(items) > _MAX_LISTED else "")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_submission(submission: Any, source: str = "<submission>") -> list[dict]:
    """Checks the structure of parsed submission JSON (not its viewpoints).

    Raises:
      SubmissionError: naming `source`, the entry index and the problem.
    """
    if not isinstance(submission, list):
        raise SubmissionError(f"{source}: expected a JSON list of trajectories, got {type(submission).__name__}")
    for i, item in enumerate(submission):
        where = f"{source}: entry {i}"
        if not isinstance(item, dict):
            raise SubmissionError(f"{where}: expected an object, got {type(item).__name__}")
        for name in ("instr_id", "trajectory"):
            if name not in item:
                raise SubmissionError(f"{where}: missing field {name!r}")
        if not isinstance(item["instr_id"], str):
            raise SubmissionError(f"{where}: 'instr_id' must be a string, got {item['instr_id']!r}")
        trajectory = item["trajectory"]
        if not isinstance(trajectory, list) or not trajectory:
            raise SubmissionError(f"{where} ({item['instr_id']}): 'trajectory' must be a non-empty list")
        for k, step in enumerate(trajectory):
            if not (
                isinstance(step, (list, tuple))
                and len(step) == 3
                and isinstance(step[0], str)
                and _is_number(step[1])
                and _is_number(step[2])
            ):
                raise SubmissionError(
                    f"{where} ({item['instr_id']}): trajectory step {k} must be "
                    f"[viewpoint_id, heading, elevation], got {step!r}"
                )
    return submission


def read_submission(path: str | pathlib.Path) -> list[dict]:
    """Reads a submission file and checks its structure (not jittable).

    Raises:
      SubmissionError: unreadable file, malformed JSON, malformed entries.
    """
    return check_submission(read_json(path, "trajectory file", SubmissionError), str(path))


def write_submission(
    path: str | pathlib.Path,
    instr_ids: Sequence[str],
    trajectories: Sequence[Sequence[str]],
    headings: Sequence[Sequence[float]] | None = None,
    elevations: Sequence[Sequence[float]] | None = None,
) -> None:
    """Writes a submission file (not jittable).

    Args:
      path: the output JSON.
      instr_ids: [N].
      trajectories: [N][H_n] viewpoint ids, start first, every hop present.
      headings: [N][H_n] radians; None writes 0.0.
      elevations: [N][H_n] radians; None writes 0.0.
    """
    n = len(instr_ids)
    for name, table in (("trajectories", trajectories), ("headings", headings), ("elevations", elevations)):
        if table is not None and len(table) != n:
            raise ValueError(f"{name} has {len(table)} rows for {n} instr_ids")
    out = []
    for i, (instr_id, traj) in enumerate(zip(instr_ids, trajectories)):
        h = [0.0] * len(traj) if headings is None else list(headings[i])
        e = [0.0] * len(traj) if elevations is None else list(elevations[i])
        if len(h) != len(traj) or len(e) != len(traj):
            raise ValueError(f"{instr_id}: {len(traj)} viewpoints, {len(h)} headings, {len(e)} elevations")
        out.append(
            {
                "instr_id": str(instr_id),
                "trajectory": [[str(v), float(a), float(b)] for v, a, b in zip(traj, h, e)],
            }
        )
    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write_text(path, json.dumps(out))


def trajectory_ids(world: World, scan: int, trajectory: np.ndarray, mask: np.ndarray) -> list[str]:
    """Viewpoint ids of the valid entries of an index trajectory ([H] int32, [H] bool)."""
    names = world.viewpoint_ids[int(scan)]
    return [names[int(v)] for v, m in zip(np.asarray(trajectory), np.asarray(mask)) if m]


def _references(
    world: World, episodes: list[dict] | EpisodeSet, source: str
) -> list[tuple[str, int, list[int], bool]]:
    """(instr_id, scan index, reference path indices, officially scored) for every episode."""
    if isinstance(episodes, EpisodeSet):
        if episodes.scan.size and int(episodes.scan.max()) >= world.num_scans:
            raise DataError(f"{episodes.source}: episodes index scans the world does not hold")
        return [
            (instr_id, int(s), [int(v) for v in p[m]], bool(scored))
            for instr_id, s, p, m, scored in zip(
                episodes.instr_ids, episodes.scan, episodes.path, episodes.path_mask, episodes.scored)
        ]
    validate_entries(episodes, source)
    out = []
    for i, entry in enumerate(episodes):
        s, path = resolve_path(entry, world, f"{source}: entry {i} (path_id {entry['path_id']})")
        out.extend((instr_id, s, path, scored) for instr_id, scored in zip(instr_ids_of(entry), officially_scored(entry)))
    return out


def validate_submission(
    world: World,
    episodes: list[dict] | EpisodeSet,
    submission: list[dict],
    source: str = "<submission>",
    episodes_source: str = "<episodes>",
    all_instructions: bool = False,
) -> dict[str, list[int]]:
    """Checks a submission against the episodes; returns instr_id -> viewpoint indices.

    Works for splits without references (test): only starts and moves are checked. Every
    episode the official evaluation scores must be present (`episodes.officially_scored`), or
    every episode with `all_instructions`; a submitted episode outside that set is checked too.

    Raises:
      SubmissionError: malformed entries, a repeated or unknown instr_id, missing instr_ids
        (how many, and which), an unknown viewpoint, a trajectory that does not start at the
        episode's start, a move between distinct viewpoints that are not adjacent.
      DataError: episodes that do not resolve in `world`.
    """
    references = _references(world, episodes, episodes_source)
    return _validate(world, references, submission, source, all_instructions)


def _validate(
    world: World, references: list[tuple[str, int, list[int], bool]], submission: list[dict], source: str,
    all_instructions: bool,
) -> dict[str, list[int]]:
    check_submission(submission, source)
    expected = {instr_id: (s, path) for instr_id, s, path, _ in references}
    seen: set[str] = set()
    repeated: list[str] = []
    unknown: list[str] = []
    for item in submission:
        instr_id = item["instr_id"]
        if instr_id in seen:
            repeated.append(instr_id)
        seen.add(instr_id)
        if instr_id not in expected:
            unknown.append(instr_id)
    if repeated:
        raise SubmissionError(f"{source}: {len(repeated)} instr_ids appear more than once: {_listing(repeated)}")
    if unknown:
        raise SubmissionError(
            f"{source}: {len(unknown)} instr_ids are not episodes of this split: {_listing(unknown)}"
        )
    required = [instr_id for instr_id, _, _, scored in references if scored or all_instructions]
    missing = [instr_id for instr_id in required if instr_id not in seen]
    if missing:
        raise SubmissionError(
            f"{source}: trajectories not provided for {len(missing)} of {len(required)} instr_ids: "
            f"{_listing(missing)}"
        )
    out: dict[str, list[int]] = {}
    for item in submission:
        instr_id = item["instr_id"]
        s, path = expected[instr_id]
        names = [step[0] for step in item["trajectory"]]
        indices = []
        for k, name in enumerate(names):
            try:
                indices.append(world.viewpoint_index(s, name))
            except DataError as err:
                raise SubmissionError(f"{source}: {instr_id}: trajectory step {k}: {err}") from None
        if indices[0] != path[0]:
            raise SubmissionError(
                f"{source}: {instr_id}: trajectory starts at {names[0]!r}, not at the episode's start "
                f"{world.viewpoint_ids[s][path[0]]!r} (trajectories must include the start position)"
            )
        for k in range(1, len(indices)):
            a, b = indices[k - 1], indices[k]
            if a != b and not np.any((world.neighbors[s, a] == b) & world.neighbor_mask[s, a]):
                raise SubmissionError(
                    f"{source}: {instr_id}: trajectory moves from {names[k - 1]!r} to {names[k]!r} "
                    f"(steps {k - 1} -> {k}) but the navigation graph of scan {world.scans[s]!r} has "
                    f"no edge between them; write every hop"
                )
        out[instr_id] = indices
    return out


def _dtw(cost: list[list[float]]) -> float:
    """Plain DTW over a cost table [n][m]; inf when empty."""
    n = len(cost)
    m = len(cost[0]) if n else 0
    if n == 0 or m == 0:
        return math.inf
    previous = [0.0] + [math.inf] * m
    for i in range(n):
        row = cost[i]
        current = [math.inf] * (m + 1)
        for j in range(1, m + 1):
            current[j] = row[j - 1] + min(previous[j], current[j - 1], previous[j - 1])
        previous = current
    return previous[m]


def score_episode(distances: np.ndarray, trajectory: Sequence[int], path: Sequence[int]) -> dict[str, float]:
    """One episode's scores in float64 (not jittable).

    Args:
      distances: [V, V] float64 shortest-path metres of the episode's scan.
      trajectory: viewpoint indices, start first (repeats allowed).
      path: reference viewpoint indices, at least two.

    Returns:
      trajectory_length, nav_error, oracle_error, success, oracle_success, spl, ndtw, sdtw,
      cls, num_hops (see `egp_jax.evaluation.metrics` for the definitions).
    """
    traj = [int(trajectory[0])]
    for v in trajectory[1:]:
        if int(v) != traj[-1]:
            traj.append(int(v))
    ref = [int(v) for v in path]
    goal = ref[-1]
    d = distances
    nav_error = float(d[traj[-1], goal])
    oracle_error = float(min(d[p, goal] for p in traj))
    success = nav_error < SUCCESS_DISTANCE
    trajectory_length = float(sum(d[a, b] for a, b in zip(traj[:-1], traj[1:])))
    shortest = float(d[ref[0], goal])
    longest = max(trajectory_length, shortest)
    spl = (shortest / longest if longest > 0 else 1.0) if success else 0.0
    cost = d[np.ix_(traj, ref)]
    ndtw = math.exp(-_dtw(cost.tolist()) / (SUCCESS_DISTANCE * len(ref)))
    coverage = float(np.mean(np.exp(-cost.min(axis=0) / SUCCESS_DISTANCE)))
    expected = coverage * float(sum(d[a, b] for a, b in zip(ref[:-1], ref[1:])))
    denominator = expected + abs(expected - trajectory_length)
    cls = coverage * (expected / denominator if denominator > 0 else 1.0)
    return {
        "trajectory_length": trajectory_length,
        "nav_error": nav_error,
        "oracle_error": oracle_error,
        "success": bool(success),
        "oracle_success": bool(oracle_error < SUCCESS_DISTANCE),
        "spl": float(spl),
        "ndtw": float(ndtw),
        "sdtw": float(ndtw) if success else 0.0,
        "cls": float(cls),
        "num_hops": len(traj) - 1,
    }


def score_submission(
    world: World,
    episodes: list[dict] | EpisodeSet,
    submission: list[dict],
    source: str = "<submission>",
    episodes_source: str = "<episodes>",
    all_instructions: bool = False,
) -> tuple[dict[str, float], list[dict]]:
    """Validates and scores a submission (NumPy float64, not jittable).

    Scores the episodes the official evaluation scores (R2R: `<path_id>_0..2` of every path;
    R4R: every instruction; `episodes.officially_scored`), or every episode with
    `all_instructions`. Submitted episodes of the split outside that set are checked but not
    scored: `summary["num_ignored"]` counts them.

    Args:
      world: holds every scan of the episodes (exact float64 distances).
      episodes: R2R/R4R entries (`load_r2r_entries`) or an `EpisodeSet` built on `world`.
      submission: parsed submission JSON (`read_submission`).
      source: the submission's name in error messages.
      episodes_source: the episodes' name in error messages.

    Returns:
      summary: `egp_jax.evaluation.metrics.SUMMARY_KEYS` -> means over the scored instructions (rates as
        fractions), and `num_ignored`.
      per_episode: one dict per scored episode, in episode order, with `instr_id` and its scores.

    Raises:
      SubmissionError: see `validate_submission`.
      DataError: episodes without a reference path (the test split cannot be scored).
    """
    references = _references(world, episodes, episodes_source)
    no_reference = [instr_id for instr_id, _, path, _ in references if len(path) < 2]
    if no_reference:
        raise DataError(
            f"{episodes_source}: {len(no_reference)} episodes have no reference path (test split?) "
            f"and cannot be scored: {_listing(no_reference)}"
        )
    trajectories = _validate(world, references, submission, source, all_instructions)
    per_episode = []
    for instr_id, s, path, scored in references:
        if scored or all_instructions:
            scores = score_episode(world.distances[s], trajectories[instr_id], path)
            per_episode.append({"instr_id": instr_id, **scores})
    summary = summarize_scores(per_episode)
    summary["num_ignored"] = len(trajectories) - len(per_episode)
    return summary, per_episode


def summarize_scores(per_episode: list[dict]) -> dict[str, float]:
    """Means of per-episode scores with the keys of `egp_jax.evaluation.metrics.summarize`."""
    n = len(per_episode)

    def mean(key: str) -> float:
        return float(np.mean([float(e[key]) for e in per_episode])) if n else 0.0

    return {
        "num_episodes": n,
        "trajectory_length": mean("trajectory_length"),
        "nav_error": mean("nav_error"),
        "oracle_error": mean("oracle_error"),
        "success_rate": mean("success"),
        "oracle_success_rate": mean("oracle_success"),
        "spl": mean("spl"),
        "ndtw": mean("ndtw"),
        "sdtw": mean("sdtw"),
        "cls": mean("cls"),
    }


def score_cli(
    connectivity_dir: str | pathlib.Path,
    episodes_path: str | pathlib.Path,
    trajectories_path: str | pathlib.Path,
    per_episode_path: str | pathlib.Path | None = None,
    all_instructions: bool = False,
) -> dict[str, float]:
    """`egp score`: scores a trajectory file against an R2R/R4R split (not jittable).

    Loads only the scans the split uses and returns the summary (the CLI prints it); with
    `per_episode_path`, writes the per-episode scores there as a JSON list.

    Raises:
      DataError / SubmissionError: naming the file and the problem.
    """
    entries = load_r2r_entries(episodes_path)
    world = load_world(connectivity_dir, {e["scan"] for e in entries})
    submission = read_submission(trajectories_path)
    summary, per_episode = score_submission(
        world, entries, submission, source=str(trajectories_path), episodes_source=str(episodes_path),
        all_instructions=all_instructions,
    )
    if per_episode_path is not None:
        pathlib.Path(per_episode_path).parent.mkdir(parents=True, exist_ok=True)
        fileio.atomic_write_text(per_episode_path, json.dumps(per_episode, indent=1))
    return summary
