"""The `mmaud-pipe` command line: a thin typer layer over `stages`.

Every command does the same four things: load its params section (command-line options
override keys before the type checks), run the stage, print its summary, and turn the
project's own errors into one line on stderr and the error class's exit code.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Protocol, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from pipeline import mapping
from pipeline.config import Compression, Preset, SynthFormat
from pipeline.errors import FormatError, PipelineError

app = typer.Typer(
    add_completion=False, no_args_is_help=True, pretty_exceptions_show_locals=False,
    help="Convert MMAUD-style recordings (ROS bags, challenge folders) into aligned, clustered, "
         "versioned training shards; train and score the LiDAR + radar fusion model.",
)
OUT = Console()
ERR = Console(stderr=True)

ParamsOption = Annotated[Path | None, typer.Option("--params", exists=True, dir_okay=False,
                                                    help="params.yaml to read (default: ./params.yaml if present)")]
QuietOption = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.")]
ExecutorOption = Annotated[str | None, typer.Option(help="Where the parallel work runs: local (processes) or ray "
                                                         "(Ray core tasks; pip install 'mmaud-pipe[ray]').")]
RayAddressOption = Annotated[str | None, typer.Option(help="executor ray: an existing cluster (\"auto\" on one of its "
                                                           "nodes, ray://HOST:10001); default: RAY_ADDRESS, else a "
                                                           "new local Ray.")]


class Summary(Protocol):
    def lines(self) -> list[str]: ...


S = TypeVar("S")


def _fail(err: PipelineError) -> None:
    one_line = " ".join(str(err).split())  # library messages sometimes span lines
    ERR.print(f"[red]error:[/red] {one_line}", markup=True, highlight=False, soft_wrap=True)
    raise typer.Exit(err.exit_code)


def _run(call: Callable[[], S]) -> S:
    """The stage's result, or its PipelineError as one line and an exit code."""
    try:
        return call()
    except PipelineError as err:
        _fail(err)
        raise  # unreachable: _fail exits


def _print(summary: Summary) -> None:
    for line in summary.lines():
        OUT.print(line, highlight=False, soft_wrap=True)


@app.command()
def synth(
    out_dir: Annotated[Path, typer.Argument(help="Directory for the recordings and manifest.json.")],
    preset: Annotated[Preset | None, typer.Option(help="demo: the repro's flights; full: real density and "
                                                       "length; challenge: UG2+ sequences.")] = None,
    seed: Annotated[int | None, typer.Option(help="Same seed and options give byte-identical files.")] = None,
    fmt: Annotated[SynthFormat | None, typer.Option("--format", help="Bag format, or challenge (the UG2+ "
                                                                     "folders of .npy frames).")] = None,
    compression: Annotated[Compression | None, typer.Option(help="ROS1 chunk compression (MMAUD: bz2).")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Flights written in parallel.")] = None,
    duration_s: Annotated[float | None, typer.Option(help="Override every flight's length (s).")] = None,
    flight: Annotated[list[str] | None, typer.Option(help="Only these drones / flight names (repeatable).")] = None,
    truth_dir: Annotated[Path | None, typer.Option(help="Where the world's exact truth goes (for score only; "
                                                        "default OUT_DIR/world_truth).")] = None,
    report: Annotated[bool, typer.Option(help="Print the flights' dynamics beside MMAUD's real V1 figures and, "
                                              "per test flight, the share of frames each LiDAR sees the drone; "
                                              "write nothing.")] = False,
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Write the synthetic MMAUD world: per flight a sensor bag and a ground-truth bag (or a
    challenge sequence), and the world's exact truth beside them."""
    from stages import synth as stage
    from stages.params import load_section

    section = _run(lambda: load_section(params, "synth", preset=preset, seed=seed, format=fmt,
                                        compression=compression, workers=workers, duration_s=duration_s))
    if report:
        for line in _run(lambda: [*stage.dynamics_report(section), "", *stage.visibility_report(section, quiet=quiet)]):
            OUT.print(line, highlight=False, soft_wrap=True)
        return
    _print(_run(lambda: stage.run(section, out_dir, flights=flight, quiet=quiet, truth_dir=truth_dir)))


@app.command()
def info(
    bags: Annotated[list[Path], typer.Argument(help="Bags: .bag, .mcap, .db3 or rosbag2 directories.")],
    topic: Annotated[list[str] | None, typer.Option(help="MODALITY=TOPIC (repeatable).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
    salvage: Annotated[bool, typer.Option(help="Scan every record (damaged bags): show only what is intact, "
                                               "and what was lost.")] = False,
) -> None:
    """Format, compression, duration, topics with types, counts, rates and modality."""
    from stages import info as stage
    from stages.params import parse_topic_overrides

    reports = _run(lambda: stage.run(bags, dict(parse_topic_overrides(topic or [])), salvage=salvage))
    if as_json:
        sys.stdout.write(json.dumps([mapping.plain(r) for r in reports], indent=2) + "\n")
        return
    for r in reports:
        OUT.print(f"[bold]{r.path}[/bold]  {r.format}, compression {r.compression}, "
                  f"{r.duration_s:.1f} s, {r.messages} messages")
        table = Table("topic", "type", "count", "rate Hz", "modality")
        for t in r.topics:
            table.add_row(t.topic, t.type, str(t.count), f"{t.rate_hz:.2f}", t.modality)
        OUT.print(table)
        if r.salvage is not None:
            OUT.print(r.salvage.line(), highlight=False, soft_wrap=True)


@app.command()
def extract(
    inputs: Annotated[list[Path], typer.Argument(help="Bags, folders of bags, or challenge folders; the last "
                                                      "argument is OUT_DIR.")],
    topic: Annotated[list[str] | None, typer.Option(help="MODALITY=TOPIC, overrides params (repeatable).")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Chunk-aligned slices per ROS1 bag decoded in "
                                                           "parallel.")] = None,
    executor: ExecutorOption = None,
    ray_address: RayAddressOption = None,
    force: Annotated[bool, typer.Option(help="Redo sequences that are already extracted.")] = False,
    salvage: Annotated[bool, typer.Option(help="Keep the intact chunks of truncated or damaged bags "
                                               "(extract.on_damaged_bag: salvage) and report what was lost.")] = False,
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Decode and align recordings into OUT_DIR/<sequence>.parquet (one row per Mid-360 frame)."""
    from pipeline import config
    from pipeline.records import ExtractSummary
    from stages import extract as stage
    from stages.params import parse_topic_overrides, section_values

    if len(inputs) < 2:
        ERR.print("error: give at least one input and the output directory: extract INPUT... OUT_DIR")
        raise typer.Exit(2)
    *sources, out_dir = inputs

    def call() -> ExtractSummary:
        values = section_values(params, "extract")
        if named := parse_topic_overrides(topic or []):
            in_params = values.get("topics") or {}
            values = {**values, "topics": {**in_params, **named} if isinstance(in_params, dict) else in_params}
        return stage.run(config.section("extract", values, workers=workers, executor=executor,
                                        ray_address=ray_address, on_damaged_bag="salvage" if salvage else None),
                         sources, out_dir,
                         quiet=quiet, force=force)

    _print(_run(call))


@app.command()
def cluster(
    extracted_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="extract's output.")],
    shards_dir: Annotated[Path, typer.Argument(help="Where the shards, manifest and filter weights go.")],
    metrics: Annotated[Path | None, typer.Option(help="Write filter and cluster metrics (JSON) here.")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Sequences clustered in parallel.")] = None,
    executor: ExecutorOption = None,
    ray_address: RayAddressOption = None,
    filter_dir: Annotated[Path | None, typer.Option("--filter", exists=True, file_okay=False,
                                                    help="Apply this trained LSTM filter (a shards dir's filter/) "
                                                         "instead of training one: recordings without ground "
                                                         "truth.")] = None,
    causal: Annotated[bool, typer.Option("--causal", help="Past frames only (params cluster.causal: true): "
                                                          "trackers over these shards are live.")] = False,
    split: Annotated[list[str] | None, typer.Option(help="Only the sequences of this split (params "
                                                         "cluster.splits); repeatable.")] = None,
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Background removal, HDBSCAN, the LSTM cluster filter, zero-padded Parquet shards."""
    from stages import cluster as stage
    from stages.params import load_section

    def call() -> Any:
        section = load_section(params, "cluster", workers=workers, executor=executor, ray_address=ray_address,
                               causal=True if causal else None)
        return stage.run(section, extracted_dir, shards_dir, metrics_path=metrics, quiet=quiet, filter_dir=filter_dir,
                         only_splits=tuple(split or ()))

    _print(_run(call))


@app.command()
def verify(shards_dir: Annotated[Path, typer.Argument(help="A shards directory with manifest.json.")]) -> None:
    """Check every shard against the manifest (sha256, rows, format version, schema)."""
    from stages import verify as stage

    problems = stage.run(shards_dir)
    for line in problems:
        ERR.print(f"[red]mismatch:[/red] {line}", highlight=False, soft_wrap=True)
    if problems:
        _fail(FormatError(f"{shards_dir}: {len(problems)} shard(s) differ from the manifest (listed above); "
                          "rebuild them with `mmaud-pipe cluster` or pull them again with `dvc pull`"))
    OUT.print(f"{shards_dir}: all shards match the manifest")


@app.command()
def train(
    shards_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="cluster's output.")],
    model_dir: Annotated[Path, typer.Argument(help="Where weights, config and curves go.")],
    variant: Annotated[str, typer.Option(help="A key of params train.variants or train.on_request.")] = "fusion_paper",
    epochs: Annotated[int | None, typer.Option(min=1, help="Override the epochs.")] = None,
    device: Annotated[str | None, typer.Option(help="cpu (default) or cuda.")] = None,
    nproc: Annotated[int, typer.Option(min=1, help="Data-parallel training processes on this machine (one GPU "
                                                   "each with cuda); the effective batch is nproc x batch_size, "
                                                   "the learning rate is not scaled. Under torchrun leave it out."
                                       )] = 1,
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Train one fusion-model variant on the training split of the shards."""
    from pipeline.config import train_variant
    from pipeline.learning.distributed import rank_from_env
    from pipeline.records import TrainSummary
    from stages import train as stage
    from stages.params import section_values

    def call() -> TrainSummary:
        overrides = {k: v for k, v in (("epochs", epochs), ("device", device)) if v is not None}
        chosen = train_variant({**section_values(params, "train"), **overrides}, variant)
        return stage.run(chosen, shards_dir, model_dir, quiet=quiet, nproc=nproc)

    summary = _run(call)
    if rank_from_env().is_main:  # under torchrun one summary, not one per rank
        _print(summary)


@app.command()
def tune(
    shards_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="cluster's output.")],
    out: Annotated[Path, typer.Argument(help="Where the chosen settings go (e.g. data/tuned/score.json).")],
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Choose score's estimator settings on the tuning splits' flights (never the test split)."""
    from stages import tune as stage
    from stages.params import load_section

    _print(_run(lambda: stage.run(load_section(params, "tune"), load_section(params, "score"), shards_dir, out,
                                  quiet=quiet)))


TunedOption = Annotated[Path | None, typer.Option(exists=True, dir_okay=False,
                                                  help="Settings `mmaud-pipe tune` chose, applied over params "
                                                       "score.")]


@app.command()
def score(
    shards_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="cluster's output.")],
    models_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="One sub-directory per variant.")],
    out_dir: Annotated[Path, typer.Argument(help="Predictions, submission CSV and plots.")],
    metrics: Annotated[Path | None, typer.Option(help="metrics JSON (e.g. metrics/score.json).")] = None,
    report: Annotated[Path | None, typer.Option(help="Markdown tables (e.g. metrics/score.md).")] = None,
    plots_dir: Annotated[Path | None, typer.Option(help="PNG plots (default OUT_DIR/plots).")] = None,
    world_truth: Annotated[Path | None, typer.Option(exists=True, file_okay=False,
                                                     help="The world's exact truth `synth` wrote (synthetic "
                                                          "recordings): every method also on every frame.")] = None,
    tuned: TunedOption = None,
    tum_dir: Annotated[Path | None, typer.Option(help="Also write TUM trajectories here (evo's format): "
                                                      "SEQUENCE/truth.tum and SEQUENCE/<variant>.<post>.tum "
                                                      "for every method.")] = None,
    live: Annotated[Path | None, typer.Option(exists=True, file_okay=False,
                                              help="The test flights clustered with `cluster --causal`: their "
                                                   "causal trackers scored too, as <estimator>:live.")] = None,
    classifier_flights: Annotated[list[str] | None, typer.Option(
        help="Score the drone-type classifier on these flights (names or globs, repeatable; default: params "
             "score.classifier_flights, else its own test flights), e.g. '*' on recordings it never saw.")] = None,
    params: ParamsOption = None,
) -> None:
    """Score every variant and the Kalman baseline on the test split; tables, plots, CSV."""
    from stages import score as stage
    from stages.formats.tuned import tuned_params
    from stages.params import load_section

    section = _run(lambda: tuned_params(load_section(params, "score", classifier_flights=classifier_flights or None),
                                        tuned))
    summary = _run(lambda: stage.run(section, shards_dir, models_dir, out_dir, metrics_path=metrics,
                                     report_path=report, plots_dir=plots_dir, world_truth_dir=world_truth,
                                     tum_dir=tum_dir, live_shards_dir=live))
    OUT.print(stage.markdown_text(summary, section))


@app.command()
def report(
    metrics: Annotated[Path, typer.Argument(help="score's --metrics JSON (e.g. metrics/score.json).")],
    markdown: Annotated[Path, typer.Argument(help="score's --report Markdown (e.g. metrics/score.md).")],
    predictions: Annotated[Path, typer.Argument(exists=True, dir_okay=False,
                                                help="score's OUT_DIR/predictions.parquet.")],
    out_path: Annotated[Path, typer.Argument(help="The page to write (e.g. metrics/score.html).")],
) -> None:
    """score's report as one self-contained HTML page: the verdict and tables, and per test flight
    interactive 3-D trajectories and errors over time (plotly; the `[view]` extra)."""
    from stages import report as stage

    _print(_run(lambda: stage.run(metrics, markdown, predictions, out_path)))


@app.command()
def view(
    shards_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="cluster's output.")],
    out_path: Annotated[Path, typer.Argument(help="The MCAP to write (open it in Foxglove).")],
    sequence: Annotated[str, typer.Option(help="The flight (a sequence name of the shards).")],
    predictions: Annotated[Path | None, typer.Option(exists=True, dir_okay=False,
                                                     help="score's predictions.parquet or a predict "
                                                          "trajectory: its tracks too.")] = None,
    method: Annotated[list[str] | None, typer.Option(help="Only these methods of --predictions (repeatable; "
                                                          "default: every one).")] = None,
) -> None:
    """One flight as each step saw it, for Foxglove: the points, the kept clusters with their LSTM
    scores, the truth and the tracks, in the rig frame, stamped."""
    from stages import view as stage

    _print(_run(lambda: stage.run(shards_dir, out_path, sequence, predictions, method or None)))


@app.command()
def predict(
    shards_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="cluster's output.")],
    models_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="One sub-directory per variant.")],
    out_dir: Annotated[Path, typer.Argument(help="Trajectories, submission CSV and plots.")],
    method: Annotated[str | None, typer.Option(help="A method name of metrics/score.json (default: params "
                                                    "predict.method).")] = None,
    classifier: Annotated[str | None, typer.Option(help="The drone-type classifier variant.")] = None,
    split: Annotated[str | None, typer.Option(help="Only this split of the shards (default: all).")] = None,
    stamps: Annotated[Path | None, typer.Option(exists=True, dir_okay=False,
                                                help="CSV of Sequence,Timestamp to give positions at (the "
                                                     "challenge's query); default: every frame.")] = None,
    tuned: TunedOption = None,
    params: ParamsOption = None,
) -> None:
    """Run a trained estimator (and the drone-type classifier) on recordings with or without
    ground truth: per-flight trajectories, the UG2+ CSV, plots."""
    from stages import predict as stage
    from stages.formats.tuned import tuned_params
    from stages.params import load_section

    _print(_run(lambda: stage.run(load_section(params, "predict", method=method, classifier=classifier, split=split),
                                  tuned_params(load_section(params, "score"), tuned), shards_dir, models_dir, out_dir,
                                  stamps_file=stamps)))
