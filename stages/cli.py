"""The `mmaud-pipe` command line: a thin typer layer over `stages`."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from pipeline.errors import PipelineError
from pipeline.synth.config import Preset
from stages.io.bagwrite import BagFormat, Compression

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


def _fail(err: PipelineError) -> None:
    one_line = " ".join(str(err).split())  # library messages sometimes span lines
    ERR.print(f"[red]error:[/red] {one_line}", markup=True, highlight=False, soft_wrap=True)
    raise typer.Exit(err.exit_code)


@app.command()
def synth(
    out_dir: Annotated[Path, typer.Argument(help="Directory for the bags and manifest.json.")],
    preset: Annotated[Preset | None, typer.Option(help="demo: 4 short flights; full: real density and length.")] = None,
    seed: Annotated[int | None, typer.Option(help="Same seed and options give byte-identical files.")] = None,
    fmt: Annotated[BagFormat | None, typer.Option("--format", help="Bag format.")] = None,
    compression: Annotated[Compression | None, typer.Option(help="ROS1 chunk compression (MMAUD: bz2).")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Flights written in parallel.")] = 2,
    duration_s: Annotated[float | None, typer.Option(help="Override every flight's length (s).")] = None,
    flight: Annotated[list[str] | None, typer.Option(help="Only these drones / flight names (repeatable).")] = None,
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Write the synthetic MMAUD world: per flight a sensor bag and a ground-truth bag.

    Values come from params.yaml's `synth:` section; options given here override them."""
    from stages import synth as stage
    from stages.params import load_params

    try:
        values = dict(load_params(params).get("synth", {}))
        chosen = {"preset": preset, "seed": seed, "format": fmt, "compression": compression, "duration_s": duration_s}
        values.update({k: v for k, v in chosen.items() if v is not None})
        overrides = {k: values[k] for k in ("topics", "types", "class_ids") if k in values}
        summary = stage.run(out_dir, preset=Preset(values.get("preset", "demo")), seed=int(values.get("seed", 0)),
                            fmt=BagFormat(values.get("format", "ros1")),
                            compression=Compression(values.get("compression", "bz2")), workers=workers,
                            duration_s=values.get("duration_s"), flights=flight, overrides=overrides, quiet=quiet)
    except (PipelineError, ValueError) as err:
        _fail(err if isinstance(err, PipelineError) else PipelineError(f"params synth: {err}"))
    for f in summary.flights:
        OUT.print(f"{f['name']}: {f['drone']} (class {f['class_id']}, {f['split']}), {len(f['files'])} files")


@app.command()
def info(
    bags: Annotated[list[Path], typer.Argument(help="Bags: .bag, .mcap, .db3 or rosbag2 directories.")],
    topic: Annotated[list[str] | None, typer.Option(help="MODALITY=TOPIC (repeatable).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
) -> None:
    """Format, compression, duration, topics with types, counts, rates and modality."""
    from stages import info as stage
    from stages.params import parse_topic_overrides

    try:
        reports = stage.run(bags, parse_topic_overrides(topic or []))
    except PipelineError as err:
        _fail(err)
    if as_json:
        sys.stdout.write(json.dumps(reports, indent=2) + "\n")
        return
    for r in reports:
        OUT.print(f"[bold]{r['path']}[/bold]  {r['format']}, compression {r['compression']}, "
                  f"{r['duration_s']:.1f} s, {r['messages']} messages")
        table = Table("topic", "type", "count", "rate Hz", "modality")
        for t in r["topics"]:
            table.add_row(t["topic"], t["type"], str(t["count"]), f"{t['rate_hz']:.2f}", t["modality"])
        OUT.print(table)


@app.command()
def extract(
    inputs: Annotated[list[Path], typer.Argument(help="Bags, folders of bags, or challenge folders; the last "
                                                      "argument is OUT_DIR.")],
    topic: Annotated[list[str] | None, typer.Option(help="MODALITY=TOPIC, overrides params (repeatable).")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Processes decompressing ROS1 chunks.")] = None,
    force: Annotated[bool, typer.Option(help="Redo sequences that are already extracted.")] = False,
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Decode and align recordings into OUT_DIR/<sequence>.parquet (one row per Mid-360 frame)."""
    from stages import extract as stage
    from stages.params import load_params, parse_topic_overrides

    if len(inputs) < 2:
        ERR.print("error: give at least one input and the output directory: extract INPUT... OUT_DIR")
        raise typer.Exit(2)
    *sources, out_dir = inputs
    try:
        values = dict(load_params(params).get("extract", {}))
        values["topics"] = {**(values.get("topics") or {}), **parse_topic_overrides(topic or [])}
        if workers is not None:
            values["workers"] = workers
        summary = stage.run(sources, out_dir, stage.ExtractParams.from_dict(values), quiet=quiet, force=force)
    except PipelineError as err:
        _fail(err)
    for name in summary["sequences"]:
        s = summary["per_sequence"][name]
        note = " (already done)" if name in summary["skipped_already_done"] else ""
        OUT.print(f"{name}: {s['rows']} rows, matched {s['matched_rows']}{note}")



@app.command()
def cluster(
    extracted_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="extract's output.")],
    shards_dir: Annotated[Path, typer.Argument(help="Where the shards, manifest and filter weights go.")],
    metrics: Annotated[Path | None, typer.Option(help="Write filter and cluster metrics (JSON) here.")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Sequences clustered in parallel.")] = None,
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Background removal, HDBSCAN, the LSTM cluster filter, zero-padded Parquet shards."""
    from stages import cluster as stage
    from stages.params import load_params

    try:
        values = dict(load_params(params).get("cluster", {}))
        if workers is not None:
            values["workers"] = workers
        summary = stage.run(extracted_dir, shards_dir, stage.ClusterParams.from_dict(values),
                            metrics_path=metrics, quiet=quiet)
    except PipelineError as err:
        _fail(err)
    test = summary["filter"].get("test", {})
    OUT.print(f"{summary['samples']} samples in {summary['shards']} shards; filter on test: "
              f"precision {test.get('precision')}, recall {test.get('recall')}, F1 {test.get('f1')}; "
              f"overflow {summary['overflow']}")


@app.command()
def verify(shards_dir: Annotated[Path, typer.Argument(help="A shards directory with manifest.json.")]) -> None:
    """Check every shard against the manifest (sha256, rows, format version, schema)."""
    from stages.io.shards import verify as check

    problems = check(shards_dir)
    for line in problems:
        ERR.print(f"[red]mismatch:[/red] {line}", highlight=False, soft_wrap=True)
    if problems:
        raise typer.Exit(5)
    OUT.print(f"{shards_dir}: all shards match the manifest")


@app.command()
def train(
    shards_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="cluster's output.")],
    model_dir: Annotated[Path, typer.Argument(help="Where weights, config and curves go.")],
    variant: Annotated[str, typer.Option(help="A key of params train.variants.")] = "fusion_paper",
    epochs: Annotated[int | None, typer.Option(min=1, help="Override the epochs.")] = None,
    device: Annotated[str | None, typer.Option(help="cpu (default) or cuda.")] = None,
    params: ParamsOption = None,
    quiet: QuietOption = False,
) -> None:
    """Train one fusion-model variant on the training split of the shards."""
    from stages import train as stage
    from stages.params import load_params

    try:
        values = dict(load_params(params).get("train", {}))
        if epochs is not None:
            values["epochs"] = epochs
        if device is not None:
            values["device"] = device
        summary = stage.run(shards_dir, model_dir, stage.variant_from_params(values, variant), quiet=quiet)
    except PipelineError as err:
        _fail(err)
    OUT.print(f"{summary['variant']}: {summary['samples']} training samples, final {summary['final']}")


@app.command()
def score(
    shards_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="cluster's output.")],
    models_dir: Annotated[Path, typer.Argument(exists=True, file_okay=False, help="One sub-directory per variant.")],
    out_dir: Annotated[Path, typer.Argument(help="Predictions, submission CSV and plots.")],
    metrics: Annotated[Path | None, typer.Option(help="metrics JSON (e.g. metrics/score.json).")] = None,
    report: Annotated[Path | None, typer.Option(help="Markdown tables (e.g. metrics/score.md).")] = None,
    plots_dir: Annotated[Path | None, typer.Option(help="PNG plots (default OUT_DIR/plots).")] = None,
    params: ParamsOption = None,
) -> None:
    """Score every variant and the Kalman baseline on the test split; tables, plots, CSV."""
    from stages import score as stage
    from stages.params import load_params

    try:
        summary = stage.run(shards_dir, models_dir, out_dir, stage.ScoreParams.from_dict(
            load_params(params).get("score", {})), metrics_path=metrics, report_path=report, plots_dir=plots_dir)
    except PipelineError as err:
        _fail(err)
    OUT.print(stage.render_report(summary))
