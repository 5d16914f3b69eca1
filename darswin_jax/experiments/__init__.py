"""Diagnostic and ablation experiments, each a `python -m darswin_jax.experiments.NAME` command."""

from __future__ import annotations

import csv
import json
import pathlib

__all__ = ["train_once", "write_csv"]


def train_once(workdir: pathlib.Path, argv: list[str], record: pathlib.Path, tag: str, what: str, *,
               progress: bool = True) -> None:  # fmt: skip
    """`train.py ARGV --workdir WORKDIR` unless it is done: a new run starts (its argv kept in `record`), a partial
    one resumes; a run made with other arguments is a ValueError, a failed training a SystemExit."""
    from darswin_jax.rundir import train_state
    from darswin_jax.train.cli import train_main

    if record.is_file() and json.loads(record.read_text())["train_argv"] != argv:
        raise ValueError(
            f"{workdir} was trained with other arguments ({json.loads(record.read_text())['train_argv']}); "
            "use another --root for this setting"
        )
    bar = [] if progress else ["--no-progress"]
    state = train_state(workdir)
    if state == "done":
        return
    print(f"[{tag}] {what}: {'resuming' if state == 'partial' else 'training'} in {workdir}", flush=True)
    if state == "new":
        workdir.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps({"train_argv": argv}, indent=2) + "\n")
        code = train_main([*argv, "--workdir", str(workdir), *bar])
    else:
        code = train_main(["--resume", "--workdir", str(workdir), *bar])
    if code:
        raise SystemExit(f"[{tag}] {what}: train.py exited with status {code}")


def write_csv(path: pathlib.Path, rows: list[dict]) -> pathlib.Path:
    """Rows (dicts) as a CSV with a header: every key of any row, in first-seen order; missing cells empty."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    return path
