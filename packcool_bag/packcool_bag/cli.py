"""packcool-bag: read, summarise, export and salvage packcool bags without a running ROS graph.

    packcool-bag info BAG            topics, types, counts, duration, episodes (partial ones counted), policies
    packcool-bag summary BAG         per episode: reward recomputed from the states vs recorded, u and sigma
                                     statistics, fail-safe steps, who commanded it; partial episodes flagged
    packcool-bag plot BAG [--out DIR] [--format png|pdf]
                                     the paper's trajectory figure per episode
    packcool-bag export BAG OUT.csv|OUT.parquet [--episode N ...] [--start T] [--end T]
                                     one row per step (state, applied command, reward, stamps, node positions)
                                     to OUT, one row per episode (the summary) to OUT.episodes.csv|.parquet
    packcool-bag compare BAG BAG ... [--out FIG] [--episode N]
                                     cumulative reward and sigma(t) of one episode overlaid in FIG
                                     (default compare.png), and a table on stdout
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

from packcool_bag.export import __doc__ as EXPORT_DOC
from packcool_bag.export import episodes_path, export_bag
from packcool_bag.reader import COMMAND_TYPE, SUMMARY_TYPE, BagError, authentic_message, open_bag, read_episodes
from packcool_bag.recover import recover
from packcool_bag.summary import bag_summary
from packcool_sim.authenticity import key_for_bag
from packcool_sim.cli import quiet_broken_pipe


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
        commanded: set[str] = set()          # the first authentic command of each topic names its policy
        for connection, _, raw in reader.messages(connections=commands) if commands else ():
            if connection.topic in commanded:
                continue
            message = authentic_message(reader, raw, connection.msgtype, key_for_bag(path))
            if message is not None:
                policies.add(message.policy)
                commanded.add(connection.topic)
                if len(commanded) == len({c.topic for c in commands}):
                    break
    if not any(t["type"].startswith("packcool_msgs/") for t in topics.values()):
        raise BagError(f"{path}: no packcool topics in the bag")
    episodes = list(read_episodes(path)) if any(t["type"] == "packcool_msgs/msg/PackState"
                                                 for t in topics.values()) else []
    return {"bag": str(path), "duration_s": duration, "topics": topics, "episodes": len(episodes),
            "partial_episodes": sum(e.partial for e in episodes), "episodes_summarised": len(summarised),
            "policies": sorted(p for p in policies if p)}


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


HELP = {"info": "Topics, types, message counts, duration, episodes (partial ones counted) and policies of a bag.",
        "summary": "One row per episode: steps, cumulative reward (recorded and recomputed from the states), u and "
                   "sigma statistics, fail-safe steps and watchdog trips, how it ended, who commanded it. The "
                   "fields are described in docs/system.md (Bags)."}


@quiet_broken_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="packcool-bag", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("info", "summary"):
        sub = commands.add_parser(name, description=HELP[name])
        sub.add_argument("bag", type=Path)
        sub.add_argument("--json", action="store_true", help="print JSON instead of a table")
    sub = commands.add_parser("plot")
    sub.add_argument("bag", type=Path)
    sub.add_argument("--out", type=Path, help="folder for the figures (default: next to the bag)")
    sub.add_argument("--format", choices=["png", "pdf"], default="png")
    sub = commands.add_parser("export", description=EXPORT_DOC.split("\n\n")[0], epilog=EXPORT_DOC.partition("\n\n")[2],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub.add_argument("bag", type=Path)
    sub.add_argument("output", type=Path, help="OUT.csv or OUT.parquet: the steps; the episodes go to "
                                               "OUT.episodes.csv or OUT.episodes.parquet")
    sub.add_argument("--episode", type=int, nargs="+", metavar="N", help="only these episodes (default: all)")
    sub.add_argument("--start", type=float, metavar="T", help="only steps with t >= T (simulation time in the episode, s)")
    sub.add_argument("--end", type=float, metavar="T", help="only steps with t <= T")
    sub = commands.add_parser("compare", description="One episode of several bags: cumulative reward and sigma(t) "
                                                     "overlaid in one figure, and a table on stdout.")
    sub.add_argument("bags", type=Path, nargs="+")
    sub.add_argument("--out", type=Path, default=Path("compare.png"), help="the figure (default compare.png; .pdf too)")
    sub.add_argument("--episode", type=int, default=0, help="the episode number to compare (default 0)")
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
            steps, episodes = export_bag(args.bag, args.output, args.episode, args.start, args.end)
            print(f"wrote {steps} step rows to {args.output} and {episodes} episode rows to {episodes_path(args.output)}")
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
