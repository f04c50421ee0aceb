"""Resuming a run: `open_run` checks the folder and loads its latest intact checkpoint with
no file of the run changed yet; `settle` then makes the changes.

A checkpoint whose content hash fails (bit rot, a copy cut short) is set aside as
`NAME.damaged` and the one before it is used, with a line in the trainer's `notes`; any
other fault of a checkpoint or of the folder is refused before a file is changed.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from td3lab.algo import fast
from td3lab.checks import need
from td3lab.config import Config, from_dict
from td3lab.errors import StateError, UsageError
from td3lab.runfolder import checkpoint as ckpt
from td3lab.runfolder import layout
from td3lab.runfolder.files import read_csv, truncate_rows, truncated_rows
from td3lab.train.envs import env_id_from_file
from td3lab.train.runinfo import resolve_device

if TYPE_CHECKING:
    from td3lab.train.member import Member
    from td3lab.train.state import Counters

# What resuming leaves to change in the folder: damaged checkpoints (and why), later ones.
Pending = tuple[list[tuple[Path, str]], list[Path]]


def open_run(
    make: Callable[..., Member],
    run: Path,
    progress: bool = True,
    env_id: str | None = None,
    until: int | None = None,
    total_steps: int | None = None,
) -> tuple[Member, Pending]:
    """The Member (`make`: its class) of a run folder at its latest intact checkpoint,
    checked and loaded with no file of the run changed yet, and what `settle` is to change.
    `env_id` is the id the user gave on the command line (see `env_id_from_file`).
    `until`: resume from the latest checkpoint at or before this step (a population's
    members resume at the step they all have); the later ones are removed when it
    settles. `total_steps`: extend the run to it (`check_extension` refuses what would not
    be exact); `settle` writes it into config.json.

    The run keeps the arithmetic it trained with (`kept_arithmetic`): the precision and
    compile setting run.json records, whatever `precision=auto` would pick here."""
    run = Path(run)
    if not run.exists():
        raise UsageError(f"{run} does not exist")
    if not run.is_dir():
        raise UsageError(f"{run} is not a run folder (it is a file)")
    values = layout.read_config(run)
    cfg = from_dict(values)
    env_id_from_file(cfg.env_id, run / layout.CONFIG, env_id)
    old_total = cfg.total_steps
    status = layout.read_status(run)
    if total_steps is not None and total_steps != old_total:
        check_extension(cfg, total_steps, layout.resume_step(run), run)
        if status.text("status") == "diverged":
            at = status.count("diverged_at_step")
            raise UsageError(
                f"{run} diverged{f' at step {at:,}' if at is not None else ''}: extended, it "
                "would diverge again there (docs/checkpoints.md, Divergence)"
            )
        # The new total checked as any config's is.
        cfg = from_dict({**values, "total_steps": total_steps})
    precision, compile, notes = kept_arithmetic(cfg, status, run)
    trainer = make(cfg, run, progress=progress, precision=precision, compile=compile)
    trainer.notes += notes
    if cfg.total_steps != old_total:
        trainer.extended_from = old_total
    trainer.lock = layout.lock_run(run)  # before touching any file of the run
    found = layout.list_checkpoints(run)
    later = [p for p in found if until is not None and layout.checkpoint_step(p.name) > until]
    found = [p for p in found if p not in later]
    damaged: list[tuple[Path, str]] = []
    loaded: Path | None = None
    for path in reversed(found):
        try:
            load_checkpoint(path, trainer.cfg, run, trainer.load_state_dict)
            trainer.resumed_from = trainer.last_checkpoint = trainer.counters.step
            loaded = path
            break
        except ckpt.DamagedFile as e:
            damaged.append((path, str(e)))
    else:
        if found:
            raise UsageError(f"{damaged[0][1]}, and no earlier checkpoint is intact")
        if until:  # a population's step that this run does not have
            raise UsageError(f"{run} has no checkpoint at or before step {until:,}")
        trainer.resumed_from = 0  # killed before its first checkpoint: start over
    check_logs(run, trainer.counters, loaded)
    return trainer, (damaged, later)


def check_logs(run: Path, counters: Counters, checkpoint: Path | None) -> None:
    """Refuse a CSV of the run that `settle` could not cut to the rows its `checkpoint`
    saw (too short, or with columns this td3lab does not write), and evaluations whose best
    is not the checkpoint's (which decides when the best policy is saved), naming them,
    before any file changes."""
    for name, header in layout.LOGS.items():
        path = layout.log_path(run, name)
        kept = truncated_rows(path, header, counters.csv_rows[name])
        if name == "evals":
            found = best_evaluation(kept.decode(errors="replace"))
            if found != counters.best_eval:
                raise UsageError(
                    f"{checkpoint or run}: its best evaluation (return, step) "
                    f"{counters.best_eval!r} is not {path.name}'s {found!r}"
                )


def best_evaluation(text: str) -> tuple[float, int] | None:
    """The first of the highest mean returns in evals.csv's `text`, and its step: what the
    loop keeps as its best evaluation. None where none can be read."""
    best = None
    try:
        for row in csv.DictReader(io.StringIO(text)):
            value, step = float(row["return_mean"]), int(row["step"])
            if best is None or value > best[0]:
                best = (value, step)
    except (KeyError, TypeError, ValueError, csv.Error):
        return None
    return best


def load_checkpoint(path: Path, cfg: Config, run: Path, load: Callable[[Any], None]) -> None:
    """Put the run of `cfg` in folder `run` back as the checkpoint saw it, through `load`
    (the trainer's `load_state_dict`, which checks every value before it loads any): a
    damaged or rewritten file is refused before any file of the run is touched."""
    loaded = ckpt.read(path, formats=(ckpt.FORMAT,))
    # Both through this td3lab's schema: a field added since the checkpoint was written
    # takes its default, which means what the run trained with. A checkpoint from before
    # the run was extended says its shorter total_steps; the checks of its state against
    # the longer schedule (`expected_counts`) answer for the rest.
    written, here = loaded.config().to_dict(), cfg.to_dict()
    if written.pop("total_steps") > here.pop("total_steps") or written != here:
        raise UsageError(f"{path} was written by a different config than {run}/{layout.CONFIG}")
    try:
        load(ckpt.read_state(loaded))
    except UsageError:
        raise
    except StateError as e:
        raise UsageError(f"{path}: {e}") from None
    except (
        KeyError,
        TypeError,
        ValueError,
        RuntimeError,
        OverflowError,
        RecursionError,
    ) as e:
        raise UsageError(f"{path} is an incomplete or damaged checkpoint ({e!r})") from None


def settle(
    run: Path,
    rows: dict[str, int],
    pending: Pending,
    step: int,
    extend_to: int | None,
    notes: list[str],
) -> None:
    """The changes of the run folder that `open_run` checked and left to do (`pending`):
    the CSVs cut to the `rows` of the checkpoint at `step`, and `extend_to`, the new
    total_steps of an extended run, written into config.json. A line for each checkpoint
    set aside goes to `notes`."""
    damaged, later = pending
    for path in layout.stale_temporaries(run):
        path.unlink(missing_ok=True)
    for path, why in damaged:
        name = layout.set_aside(path)
        notes.append(f"{why}; set aside as {name}, resuming from step {step}")
    for path in later:  # the population recomputes them, exactly
        path.unlink(missing_ok=True)
    for name, header in layout.LOGS.items():
        truncate_rows(layout.log_path(run, name), header, rows[name])
    if extend_to is not None:  # every check has passed: the new end
        values = layout.read_config(run)
        if values.get("total_steps") != extend_to:
            layout.write_config(run, {**values, "total_steps": extend_to})


def episode_start(run: Path, episodes: int) -> int | None:
    """The step at which the episode in progress of a checkpoint that saw `episodes`
    episodes end began: where the last of them ended, which only episodes.csv says (0
    before the first ends). None where episodes.csv lacks that row: `open_run` refuses
    a CSV shorter than its checkpoint saw, naming it."""
    if episodes == 0:
        return 0
    path = layout.log_path(run, "episodes")
    rows = read_csv(path) if path.is_file() else []
    if len(rows) < episodes:
        return None
    row = rows[episodes - 1]
    ended = row.get("step") or ""
    need(
        row.get("episode") == str(episodes - 1) and ended.isdigit(),
        f"{path.name} row {episodes} does not say where episode {episodes - 1} ended",
    )
    return int(ended)


def check_extension(cfg: Config, total_steps: int, done: int, run: Path) -> None:
    """Refuse, in one line, to train a run of `cfg` whose latest checkpoint is at step
    `done` to `total_steps` instead, where that would not give the run trained to
    `total_steps` from the start: a shorter run (it may have trained past its new end),
    or a longer one after its final evaluation at a step that is no multiple of
    `eval_every` (`Loop._eval_due`), which that run would not have. Nothing else of a run
    depends on its total_steps (exploration decays over `noise_decay_steps`)."""
    old = cfg.total_steps
    if total_steps < old:
        raise UsageError(
            f"{run} trains to {old:,} steps ({done:,} done); --total-steps {total_steps:,} "
            "would shorten it, and a run can only be extended"
        )
    odd_end = total_steps > old and cfg.eval_episodes > 0 and old % cfg.eval_every
    # evals.csv, not the checkpoint's step: a TD7 batch cut short at the old end has its
    # checkpoint there but not yet the evaluation that follows the batch.
    if odd_end and _evaluated_at(run, old):
        raise UsageError(
            f"{run} cannot be extended exactly: it evaluated at its end, step {old:,}, no "
            f"multiple of eval_every={cfg.eval_every:,}; a run trained to {total_steps:,} "
            "from the start has no evaluation there"
        )


def _evaluated_at(run: Path, step: int) -> bool:
    """Whether evals.csv has a row at `step`, though the latest checkpoint may predate it (a
    kill during the final checkpoint): the best policy that evaluation saved is on disk."""
    path = layout.log_path(run, "evals")
    try:
        return path.is_file() and any(row.get("step") == str(step) for row in read_csv(path))
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise UsageError(f"{path} cannot be read ({e})") from None


def kept_arithmetic(
    cfg: Config, status: layout.Status, run: Path
) -> tuple[str | None, bool | None, list[str]]:
    """The precision and compile setting a resumed run of `cfg` keeps, and a line for the
    user where they differ from what this machine would pick. Where the config leaves
    them to the machine (`precision=auto`; compile=true, eager where there was no
    compiler), run.json's record of what the run trained with stands: a run started in
    fp32 goes on in fp32 on a CPU with native bfloat16. None: the config's (a run.json
    from before these were recorded, or none yet)."""
    path, recorded = run / layout.STATUS, status.values or {}
    device = resolve_device(cfg.device)
    precision, compile, notes = None, None, []
    if status.values is None and cfg.precision == "auto" and layout.list_checkpoints(run):
        notes.append(
            f"{status.problem}, so the arithmetic it trained with is unknown; resuming in "
            f"{fast.resolve_precision('auto', device)}, what precision=auto picks here"
        )
    if "precision" in recorded:
        value = recorded["precision"]
        if value not in ("fp32", "bf16"):
            raise UsageError(f"{path} says precision {value!r}, which is neither fp32 nor bf16")
        if cfg.precision == "auto":
            precision, here = value, fast.resolve_precision("auto", device)
            if value != here:
                notes.append(
                    f"trained in {value}; resuming in {value} (precision=auto would pick "
                    f"{here} on this machine)"
                )
    if "compiled" in recorded:
        value = recorded["compiled"]
        if not isinstance(value, bool):
            raise UsageError(f"{path} says compiled {value!r}, which is neither true nor false")
        if cfg.compile and not value:
            compile = False
            if fast.compiler_missing(device) is None:
                notes.append(
                    "trained with the update eager (compile=true could not compile it "
                    "there); resuming eagerly"
                )
    return precision, compile, notes
