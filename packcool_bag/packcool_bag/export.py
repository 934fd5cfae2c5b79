"""A bag as tables for analysis (packcool-bag export): one row per recorded step, one per episode beside it.

Steps table (OUT.csv or OUT.parquet), one row per state of every episode, in step order:

    topic, episode, step          the PackState topic, its episode and step (0 = the initial state)
    t, stamp_ns, log_time_ns      simulation time in the episode [s]; the state's header stamp (sim time since
                                  the sim started) and the time the recorder logged it (wall clock) [ns]
    sigma, fail_safe              the coolant speed applied in the step that led to this state, and whether it
                                  was the watchdog's fail-safe sigma (step 0: NaN, False)
    controller_id, policy         who sent that command: the recorded CoolingCommand of this episode with the
                                  applied sigma and the latest step before this one ("" on fail-safe steps,
                                  at step 0 and where the bag holds no matching command)
    reward                        reward of that step (step 0: NaN)
    terminated, truncated         this state ended the episode (blow-up / step limit)
    plant, dt, x0, dx             the plant's name, time step and grid
    x_0.., u_0.., w_0..           node positions, pack and coolant temperature at each node
    parameter.NAME                the plant's parameters as it reports them by name (parameter.resistance, ...)
    any other PackState field     flattened: a scalar as one column, a number list as NAME_0.., a key/value
                                  list as NAME.KEY (plant_parameters_0.. for an older positional [D, R, U, k])

Episodes table (OUT.episodes.csv / .parquet): the rows of ``packcool-bag summary`` (lists joined with
"; "), plus sim_* columns, the plant's own EpisodeSummary where the bag has one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from packcool_bag.reader import BagError, Commands, Episode, read_commands, read_episodes
from packcool_bag.summary import summary_rows

FORMATS = (".csv", ".parquet")
STATE_COLUMNS = {"header", "episode", "step", "t", "dt", "x0", "dx", "u", "w", "sigma", "reward", "terminated",
                 "truncated", "fail_safe", "plant"}


def episodes_path(out: Path) -> Path:
    """Where the episode table goes: OUT.episodes.csv beside OUT.csv."""
    return out.with_name(f"{out.stem}.episodes{out.suffix}")


def flatten(message: object, skip: set[str] = frozenset(), prefix: str = "") -> dict[str, object]:
    """A message's fields as flat columns: scalars as they are, number lists per index, key/value lists per key,
    the plant parameters reported by name (parameter_names, parameter_values) as parameter.NAME."""
    columns: dict[str, object] = {}
    names = getattr(message, "parameter_names", None)
    values = np.asarray(getattr(message, "parameter_values", ()), dtype=np.float64).tolist()
    if names is not None and len(names) == len(values):      # else both are exported as they are
        columns.update({f"{prefix}parameter.{name}": value for name, value in zip(names, values)})
        skip = set(skip) | {"parameter_names", "parameter_values"}
    for name in getattr(message, "__dataclass_fields__", {}):
        if name in skip or name.startswith("_"):
            continue
        value = getattr(message, name)
        column = prefix + name
        if isinstance(value, (bool, int, float, str, np.generic)):
            columns[column] = value.item() if isinstance(value, np.generic) else value
        elif isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
            columns.update({f"{column}_{i}": item for i, item in enumerate(value.tolist())})
        elif isinstance(value, (list, tuple)) and all(isinstance(item, str) for item in value):
            columns[column] = "; ".join(value)
        elif isinstance(value, (list, tuple)):        # key/value messages: NAME.KEY
            for item in value:
                fields = list(getattr(item, "__dataclass_fields__", {}))
                if len(fields) >= 2 and isinstance(getattr(item, fields[0]), str):
                    columns[f"{column}.{getattr(item, fields[0])}"] = getattr(item, fields[1])
    return columns


def applied_commands(episode: Episode, commands: list) -> tuple[list[str], list[str]]:
    """(controller_id, policy) of the command behind each state's sigma: same sigma, latest step before it."""
    by_step: dict[int, list] = {}
    for command in commands:
        by_step.setdefault(int(command.step), []).append(command)
    answered = sorted(by_step)
    ids, policies = [""], [""]
    position = 0
    for step, sigma, fail_safe in zip(episode.step[1:], episode.sigma, episode.fail_safe):
        while position < len(answered) and answered[position] < step:
            position += 1
        match = None if fail_safe else next(
            (command for index in range(position - 1, -1, -1) for command in by_step[answered[index]]
             if command.sigma == sigma), None)
        ids.append(getattr(match, "controller_id", "") if match is not None else "")
        policies.append(match.policy if match is not None else "")
    return ids, policies


def step_columns(episode: Episode, commands: list, start: float | None, end: float | None) -> dict[str, np.ndarray]:
    """The steps table's columns for one episode, the rows with start <= t <= end."""
    nan, rows = np.array([np.nan]), len(episode.step)
    ids, policies = applied_commands(episode, commands)
    first = episode.messages[0]
    columns: dict[str, np.ndarray] = {
        "topic": np.full(rows, episode.topic), "episode": np.full(rows, episode.episode), "step": episode.step,
        "t": episode.t, "stamp_ns": episode.stamp, "log_time_ns": episode.log_time,
        "sigma": np.concatenate([nan, episode.sigma]), "fail_safe": np.concatenate([[False], episode.fail_safe]),
        "controller_id": np.array(ids), "policy": np.array(policies),
        "reward": np.concatenate([nan, episode.reward]),
        "terminated": np.array([bool(m.terminated) for m in episode.messages]),
        "truncated": np.array([bool(m.truncated) for m in episode.messages]),
        "plant": np.array([m.plant for m in episode.messages]), "dt": np.array([m.dt for m in episode.messages]),
        "x0": np.full(rows, first.x0), "dx": np.full(rows, first.dx)}
    columns.update({f"x_{i}": np.full(rows, position) for i, position in enumerate(episode.x)})
    columns.update({f"u_{i}": episode.u[:, i] for i in range(episode.u.shape[1])})
    columns.update({f"w_{i}": episode.w[:, i] for i in range(episode.w.shape[1])})
    extra = [flatten(message, STATE_COLUMNS) for message in episode.messages]
    for name in dict.fromkeys(name for row in extra for name in row):
        columns[name] = np.array([row.get(name) for row in extra])
    keep = np.ones(rows, dtype=bool)
    if start is not None:
        keep &= episode.t >= start
    if end is not None:
        keep &= episode.t <= end
    return {name: values[keep] for name, values in columns.items()}


def table(rows: list[dict[str, np.ndarray]]):
    """One pyarrow table from per-episode column dicts (a column an episode lacks is null there)."""
    import pyarrow as pa

    names = list(dict.fromkeys(name for row in rows for name in row))
    parts = [pa.table({name: row.get(name, pa.nulls(len(next(iter(row.values()))))) for name in names}) for row in rows]
    return pa.concat_tables(parts, promote_options="permissive")


def write_table(result, out: Path) -> None:
    import pyarrow.csv as pa_csv
    import pyarrow.parquet as pq

    if out.suffix == ".parquet":
        pq.write_table(result, out)
    else:
        pa_csv.write_csv(result, out)


def episode_rows(episodes: list[Episode], commands: Commands) -> list[dict[str, np.ndarray]]:
    """The episodes table: summary rows (lists joined) and the plant's EpisodeSummary as sim_* columns."""
    rows = []
    for episode, row in zip(episodes, summary_rows(episodes, commands)):
        flat = {name: "; ".join(value) if isinstance(value, list) else value for name, value in row.items()}
        summary = commands.summaries.get((episode.topic.rpartition("/")[0], episode.episode))
        if summary is not None:
            flat.update(flatten(summary, {"header"}, prefix="sim_"))
        rows.append({name: np.array([value]) for name, value in flat.items()})
    return rows


def export_bag(path: Path, out: Path, episodes: list[int] | None = None, start: float | None = None,
               end: float | None = None) -> tuple[int, int]:
    """Write the steps table to ``out`` and the episodes table beside it; (step rows, episode rows)."""
    if out.suffix not in FORMATS:
        raise BagError(f"{out}: export writes .csv or .parquet")
    for name, value in (("--start", start), ("--end", end)):
        if value is not None and not np.isfinite(value):
            raise BagError(f"{name} {value}: need a finite time in seconds")
    if start is not None and end is not None and end < start:
        raise BagError(f"--end {end} is before --start {start}")
    if not out.parent.is_dir():
        raise BagError(f"{out}: the folder {out.parent} does not exist")
    chosen = [e for e in read_episodes(path) if episodes is None or e.episode in episodes]
    if not chosen:
        raise BagError(f"{path}: no episode {' '.join(map(str, episodes))} in the bag" if episodes
                       else f"{path}: no episode to export")
    commands = read_commands(path)
    steps = [step_columns(e, commands.commands.get((e.topic.rpartition("/")[0], e.episode), []), start, end)
             for e in chosen]
    steps = [columns for columns in steps if len(columns["step"])]
    if not steps:
        raise BagError(f"{path}: no step with {start if start is not None else '-inf'} <= t <= "
                       f"{end if end is not None else 'inf'} in the chosen episodes")
    step_table, episode_table = table(steps), table(episode_rows(chosen, commands))
    try:
        write_table(step_table, out)
        write_table(episode_table, episodes_path(out))
    except OSError as error:          # pyarrow's and the OS's: read-only, full disk, no permission
        raise BagError(f"{out}: cannot write it: {str(error).splitlines()[0]}") from None
    return step_table.num_rows, episode_table.num_rows
