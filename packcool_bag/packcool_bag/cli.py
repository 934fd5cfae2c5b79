"""packcool-bag: read, summarise and salvage packcool bags without a running ROS graph.

    packcool-bag info BAG            topics, types, counts, duration, episodes (partial ones counted), policies
    packcool-bag summary BAG         per episode: reward recomputed from the states vs recorded, u and sigma
                                     statistics, fail-safe steps, who commanded it; partial episodes flagged
    packcool-bag plot BAG [--out DIR] [--format png|pdf]
                                     the paper's trajectory figure per episode
    packcool-bag export BAG OUT.csv|OUT.parquet
                                     one row per step: episode, step, t, sigma, reward, u_0.., w_0..
    packcool-bag compare BAG BAG ... [--out FIG] [--episode N]
                                     cumulative reward and sigma(t) overlaid, and a table
    packcool-bag play BAG [--rate F] [--loop] [--start S]
                                     publish the bag's messages on their topics, with /clock
    packcool-bag recover BAG OUT     salvage a bag whose writer was killed into the new bag OUT

Errors (not a bag, a truncated, empty or random file, no packcool topics) print one `error:` line
and exit with 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from packcool_bag.reader import BagError, open_bag, read_episodes
from packcool_bag.recover import recover
from packcool_sim.authenticity import key_for_bag

SUMMARY_TYPE = "packcool_msgs/msg/EpisodeSummary"
COMMAND_TYPE = "packcool_msgs/msg/CoolingCommand"


def bag_info(path: Path) -> dict:
    """Topics, duration, policies; episodes from the states (as summary lists them) and those summarised."""
    with open_bag(path) as reader:
        topics = {c.topic: {"type": c.msgtype, "messages": c.msgcount} for c in reader.connections}
        duration = (reader.end_time - reader.start_time) * 1e-9 if reader.message_count else 0.0
        policies: set[str] = set()
        summarised: set[tuple[str, int]] = set()
        summaries = [c for c in reader.connections if c.msgtype == SUMMARY_TYPE]
        for connection, _, raw in reader.messages(connections=summaries) if summaries else ():   # [] means all
            message = authentic_message(reader, raw, connection.msgtype, key_for_bag(path))
            if message is None:
                continue
            policies.add(message.policy)
            summarised.add((connection.topic, int(message.episode)))
        commands = [c for c in reader.connections if c.msgtype == COMMAND_TYPE]
        for connection, _, raw in reader.messages(connections=commands) if commands else ():
            message = authentic_message(reader, raw, connection.msgtype, key_for_bag(path))
            if message is not None:
                policies.add(message.policy)
                break
    if not any(t["type"].startswith("packcool_msgs/") for t in topics.values()):
        raise BagError(f"{path}: no packcool topics in the bag")
    episodes = list(read_episodes(path)) if any(t["type"] == "packcool_msgs/msg/PackState"
                                                 for t in topics.values()) else []
    return {"bag": str(path), "duration_s": duration, "topics": topics, "episodes": len(episodes),
            "partial_episodes": sum(e.partial for e in episodes), "episodes_summarised": len(summarised),
            "policies": sorted(p for p in policies if p)}


def authentic_message(reader, raw: bytes, msgtype: str, key):
    """A summary or command, deserialised; None for one that does not deserialise or, with the run's key,
    is not signed with it (another publisher's forgery)."""
    try:
        message = reader.deserialize(raw, msgtype)
    except Exception:  # not this type's CDR: skipped, as read_episodes skips such states
        return None
    if key is not None and not (key.summary_is_authentic(message) if msgtype == SUMMARY_TYPE
                                else key.command_is_authentic(message)):
        return None
    return message


def commanders(path: Path) -> dict[tuple[str, int], dict[str, list[str]]]:
    """Per (namespace, episode): the senders the sim applied (its EpisodeSummary) and every sender in the bag."""
    result: dict[tuple[str, int], dict[str, list[str]]] = {}
    with open_bag(path) as reader:
        wanted = [c for c in reader.connections if c.msgtype in (SUMMARY_TYPE, COMMAND_TYPE)]
        key = key_for_bag(path)
        for connection, _, raw in reader.messages(connections=wanted) if wanted else ():
            message = authentic_message(reader, raw, connection.msgtype, key)
            if message is None:
                continue
            namespace = connection.topic.rpartition("/")[0]
            entry = result.setdefault((namespace, int(message.episode)), {"applied": [], "senders": []})
            if connection.msgtype == SUMMARY_TYPE:
                entry["applied"] = list(message.controllers)
            else:
                sender = f"{getattr(message, 'controller_id', '')} ({message.policy})"
                if sender not in entry["senders"]:
                    entry["senders"].append(sender)
    return result


def bag_summary(path: Path) -> list[dict]:
    """One row per episode of every state topic, partial ones included and flagged."""
    rows = []
    episodes = list(read_episodes(path))
    who = commanders(path) if episodes else {}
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


def plot_bag(path: Path, out: Path, fmt: str = "png") -> list[Path]:
    from packcool_sim.plotting import save_figure, trajectory_figure

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for episode in read_episodes(path):
        name = episode.topic.strip("/").replace("/", "_")
        figure = trajectory_figure(episode.t, episode.x, episode.sigma, episode.u, episode.w,
                                   title=f"{episode.topic}, episode {episode.episode}: "
                                         f"cumulative reward {episode.cumulative_reward:.2f}")
        written.append(save_figure(figure, out / f"{name}_episode{episode.episode}.{fmt}"))
    return written


def export_bag(path: Path, out: Path) -> int:
    """Per-step table; the state after each step with the sigma and reward of that step (step 0: NaN)."""
    import pyarrow as pa
    import pyarrow.csv as pa_csv
    import pyarrow.parquet as pq

    columns: dict[str, list[np.ndarray]] = {}
    for episode in read_episodes(path):
        steps = episode.steps + 1
        nan = np.array([np.nan])
        parts = {"topic": np.full(steps, episode.topic), "episode": np.full(steps, episode.episode),
                 "step": episode.step, "t": episode.t, "sigma": np.concatenate([nan, episode.sigma]),
                 "reward": np.concatenate([nan, episode.reward])}
        parts.update({f"u_{i}": episode.u[:, i] for i in range(episode.u.shape[1])})
        parts.update({f"w_{i}": episode.w[:, i] for i in range(episode.w.shape[1])})
        for key, value in parts.items():
            columns.setdefault(key, []).append(value)
    if not columns:
        raise BagError(f"{path}: no complete episode to export")
    table = pa.table({key: np.concatenate(values) for key, values in columns.items()})
    if out.suffix == ".parquet":
        pq.write_table(table, out)
    elif out.suffix == ".csv":
        pa_csv.write_csv(table, out)
    else:
        raise BagError(f"{out}: export writes .csv or .parquet")
    return table.num_rows


def figure_path(out: Path, default_name: str) -> Path:
    """Where a figure asked for with --out goes: OUT itself (.png or .pdf), else OUT/default_name (a folder)."""
    return out if out.suffix in (".png", ".pdf") and not out.is_dir() else out / default_name


def compare_bags(paths: list[Path], out: Path, episode_number: int) -> tuple[list[dict], Path]:
    """The table of each bag's episode ``episode_number`` and the overlay figure's path (see figure_path)."""
    from packcool_sim.plotting import overlay_figure, save_figure

    series, rows = [], []
    for path in paths:
        chosen = [e for e in read_episodes(path) if e.episode == episode_number]
        if not chosen:
            raise BagError(f"{path}: no episode {episode_number}")
        episode = chosen[0]
        label = path.name if path.name != "bag" else path.parent.name
        series.append((label, episode.t[1:], episode.sigma, episode.reward))
        rows.append({"bag": label, "episode": episode_number, "cumulative_reward": episode.cumulative_reward,
                     "u_max": float(episode.u.max()), "sigma_mean": float(episode.sigma.mean())})
    written = save_figure(overlay_figure(series, title=f"episode {episode_number}"), figure_path(out, "compare.png"))
    return rows, written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="packcool-bag", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("info", "summary"):
        sub = commands.add_parser(name)
        sub.add_argument("bag", type=Path)
        sub.add_argument("--json", action="store_true", help="print JSON instead of a table")
    sub = commands.add_parser("plot")
    sub.add_argument("bag", type=Path)
    sub.add_argument("--out", type=Path, help="folder for the figures (default: next to the bag)")
    sub.add_argument("--format", choices=["png", "pdf"], default="png")
    sub = commands.add_parser("export")
    sub.add_argument("bag", type=Path)
    sub.add_argument("output", type=Path, help="OUT.csv or OUT.parquet")
    sub = commands.add_parser("compare")
    sub.add_argument("bags", type=Path, nargs="+")
    sub.add_argument("--out", type=Path, default=Path("compare.png"))
    sub.add_argument("--episode", type=int, default=0)
    sub = commands.add_parser("play")
    sub.add_argument("bag", type=Path)
    sub.add_argument("--rate", type=float, default=1.0, help="speed factor over the recorded timing")
    sub.add_argument("--loop", action="store_true")
    sub.add_argument("--start", type=float, default=0.0, help="skip the first S seconds of the bag")
    sub.add_argument("--wait", type=float, default=2.0, help="seconds to wait for a subscriber before playing")
    sub = commands.add_parser("recover")
    sub.add_argument("bag", type=Path)
    sub.add_argument("output", type=Path)
    args = parser.parse_args(argv)
    try:
        if args.command == "info":
            info = bag_info(args.bag)
            if args.json:
                print(json.dumps(info))
            else:
                print(f"bag: {info['bag']}\nduration: {info['duration_s']:.3f} s\n"
                      f"episodes: {info['episodes']} ({info['partial_episodes']} partial), "
                      f"{info['episodes_summarised']} summarised by the plant\n"
                      f"policies: {', '.join(info['policies']) or '-'}")
                for topic, entry in sorted(info["topics"].items()):
                    print(f"  {topic:40s} {entry['type']:40s} {entry['messages']:>9d}")
        elif args.command == "summary":
            rows = bag_summary(args.bag)
            if args.json:
                print(json.dumps(rows))
            else:
                print("topic                episode  steps  cumulative  recomputed  match   u min   u max  sigma mean  "
                      "fail-safe (trips)  ended      partial              commanded by")
                for r in rows:
                    partial = (f"steps {r['first_step']}..{r['last_step']}, {r['missing_steps']} missing"
                               if r["partial"] else "no")
                    print(f"{r['topic']:20s} {r['episode']:7d} {r['steps']:6d} {r['cumulative_reward']:11.3f} "
                          f"{r['recomputed_reward']:11.3f}  {'yes' if r['rewards_match'] else 'NO':5s} {r['u_min']:7.2f} "
                          f"{r['u_max']:7.2f} {r['sigma_mean']:11.3f} {r['fail_safe_steps']:10d} ({r['watchdog_trips']:3d})   "
                          f"{r['ended']:10s} {partial:20s} {', '.join(r['controllers'] or r['senders']) or '-'}")
        elif args.command == "plot":
            for written in plot_bag(args.bag, args.out or args.bag.parent / "plots", args.format):
                print(written)
        elif args.command == "export":
            print(f"wrote {export_bag(args.bag, args.output)} rows to {args.output}")
        elif args.command == "compare":
            rows, written = compare_bags(args.bags, args.out, args.episode)
            for r in rows:
                print(f"{r['bag']:40s} episode {r['episode']}: cumulative reward {r['cumulative_reward']:10.3f}, "
                      f"u max {r['u_max']:6.2f}, sigma mean {r['sigma_mean']:.3f}")
            print(f"figure: {written}")
        elif args.command == "play":
            from packcool_bag.play import play

            return play(args.bag, args.rate, args.loop, args.start, args.wait)
        else:
            result = recover(args.bag, args.output)
            print(f"recovered {result.messages} messages into {result.output} (reading stopped: {result.stopped_by})")
            for topic, count in sorted(result.per_topic.items()):
                print(f"  {topic:40s} {count:>9d}")
    except BagError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
