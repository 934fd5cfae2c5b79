"""packcool-bag: read, summarise and salvage packcool bags without a running ROS graph.

    packcool-bag info BAG            topics, types, counts, duration, episodes, policies
    packcool-bag summary BAG         per episode: reward recomputed from the states vs recorded, u and sigma
                                     statistics, fail-safe steps
    packcool-bag recover BAG OUT     salvage a bag whose writer was killed into the new bag OUT

Errors (not a bag, a truncated bag, no packcool topics) print one line and exit with 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import ReaderError

from packcool_bag.reader import BagError, read_episodes
from packcool_bag.recover import recover
from packcool_bag.typestore import packcool_typestore


def bag_info(path: Path) -> dict:
    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    try:
        with AnyReader([path], default_typestore=packcool_typestore()) as reader:
            topics = {c.topic: {"type": c.msgtype, "messages": c.msgcount} for c in reader.connections}
            duration = (reader.end_time - reader.start_time) * 1e-9 if reader.message_count else 0.0
            policies: set[str] = set()
            episodes: set[tuple[str, int]] = set()
            summaries = [c for c in reader.connections if c.msgtype == "packcool_msgs/msg/EpisodeSummary"]
            for connection, _, raw in reader.messages(connections=summaries) if summaries else ():   # [] means all
                message = reader.deserialize(raw, connection.msgtype)
                policies.add(message.policy)
                episodes.add((connection.topic, int(message.episode)))
            commands = [c for c in reader.connections if c.msgtype == "packcool_msgs/msg/CoolingCommand"]
            for connection, _, raw in reader.messages(connections=commands) if commands else ():
                policies.add(reader.deserialize(raw, connection.msgtype).policy)
                break
    except (ReaderError, OSError, ValueError, KeyError) as error:
        raise BagError(f"{path}: not a readable rosbag2 bag ({error}); a killed recording needs "
                       f"`packcool-bag recover`") from None
    if not any(t["type"].startswith("packcool_msgs/") for t in topics.values()):
        raise BagError(f"{path}: no packcool topics in the bag")
    return {"bag": str(path), "duration_s": duration, "topics": topics, "episodes_summarised": len(episodes),
            "policies": sorted(p for p in policies if p)}


def bag_summary(path: Path) -> list[dict]:
    rows = []
    for episode in read_episodes(path):
        recomputed = episode.recomputed_reward
        rows.append({
            "topic": episode.topic, "episode": episode.episode, "steps": episode.steps,
            "cumulative_reward": episode.cumulative_reward, "recomputed_reward": float(recomputed.sum()),
            "rewards_match": bool(np.allclose(recomputed, episode.reward, rtol=1e-9, atol=1e-12)),
            "u_min": float(episode.u.min()), "u_max": float(episode.u.max()), "u_mean": float(episode.u.mean()),
            "sigma_mean": float(episode.sigma.mean()) if episode.steps else float("nan"),
            "sigma_std": float(episode.sigma.std()) if episode.steps else float("nan"),
            "fail_safe_steps": int(episode.fail_safe.sum()),
            "ended": "terminated" if episode.terminated else "truncated" if episode.truncated else "cut off",
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="packcool-bag", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("info", "summary"):
        sub = commands.add_parser(name)
        sub.add_argument("bag", type=Path)
        sub.add_argument("--json", action="store_true", help="print JSON instead of a table")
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
                      f"episodes summarised: {info['episodes_summarised']}\npolicies: {', '.join(info['policies']) or '-'}")
                for topic, entry in sorted(info["topics"].items()):
                    print(f"  {topic:40s} {entry['type']:40s} {entry['messages']:>9d}")
        elif args.command == "summary":
            rows = bag_summary(args.bag)
            if args.json:
                print(json.dumps(rows))
            else:
                print("topic                episode  steps  cumulative  recomputed  match   u min   u max  sigma mean  fail-safe  ended")
                for r in rows:
                    print(f"{r['topic']:20s} {r['episode']:7d} {r['steps']:6d} {r['cumulative_reward']:11.3f} "
                          f"{r['recomputed_reward']:11.3f}  {'yes' if r['rewards_match'] else 'NO':5s} {r['u_min']:7.2f} "
                          f"{r['u_max']:7.2f} {r['sigma_mean']:11.3f} {r['fail_safe_steps']:10d}  {r['ended']}")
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
