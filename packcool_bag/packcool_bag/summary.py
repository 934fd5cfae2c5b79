"""Per-episode summaries of a bag: what ``packcool-bag summary`` prints and ``export`` writes beside the steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from packcool_bag.reader import Commands, Episode, read_commands, read_episodes


def commanders(commands: Commands) -> dict[tuple[str, int], dict[str, list[str]]]:
    """Per (namespace, episode): the senders the sim applied (its EpisodeSummary) and every sender in the bag."""
    result: dict[tuple[str, int], dict[str, list[str]]] = {}
    for key in {*commands.commands, *commands.summaries}:
        summary = commands.summaries.get(key)
        senders = [f"{getattr(m, 'controller_id', '')} ({m.policy})" for m in commands.commands.get(key, [])]
        result[key] = {"applied": list(summary.controllers) if summary is not None else [],
                       "senders": list(dict.fromkeys(senders))}
    return result


def summary_rows(episodes: list[Episode], commands: Commands) -> list[dict]:
    """One row per episode (what ``packcool-bag summary`` prints), from episodes and the bag's commands."""
    rows = []
    who = commanders(commands)
    for episode in episodes:
        recomputed = episode.recomputed_reward
        commanded = who.get((episode.topic.rpartition("/")[0], episode.episode), {"applied": [], "senders": []})
        rows.append({
            "topic": episode.topic, "episode": episode.episode, "steps": episode.steps,
            "first_step": int(episode.step[0]), "last_step": int(episode.step[-1]),
            "missing_steps": episode.missing_steps, "partial": episode.partial,
            "controllers": commanded["applied"], "senders": commanded["senders"],
            "cumulative_reward": episode.cumulative_reward, "recomputed_reward": float(recomputed.sum()),
            "rewards_match": bool(np.allclose(recomputed, episode.reward, rtol=1e-9, atol=1e-12)),
            "u_min": float(episode.u.min()), "u_max": float(episode.u.max()), "u_mean": float(episode.u.mean()),
            "sigma_mean": float(episode.sigma.mean()) if episode.steps else float("nan"),
            "sigma_std": float(episode.sigma.std()) if episode.steps else float("nan"),
            "fail_safe_steps": int(episode.fail_safe.sum()),
            "watchdog_trips": int(np.sum(np.diff(np.concatenate([[False], episode.fail_safe]).astype(int)) == 1)),
            "ended": "terminated" if episode.terminated else "truncated" if episode.truncated else "cut off",
        })
    return rows


def bag_summary(path: Path) -> list[dict]:
    """One row per episode of every state topic, partial ones included and flagged."""
    episodes = list(read_episodes(path))
    return summary_rows(episodes, read_commands(path) if episodes else Commands({}, {}))
