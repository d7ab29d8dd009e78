"""New recordings in, trajectories out: cluster with a trained filter, predict, classify."""

from __future__ import annotations

import csv
import html
import json
import re
import shutil
import subprocess
from dataclasses import dataclass, replace
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import (
    DEFAULT_CLASS_IDS,
    BagFormat,
    ClusterFilterParams,
    ClusterParams,
    Compression,
    ExtractParams,
    HdbscanParams,
    PredictParams,
    Preset,
    ScoreParams,
    train_variant,
)
from pipeline.dataset import sequences_of
from pipeline.evaluation.builders import training_prior, trajectory_methods
from pipeline.evaluation.classification import classifier_test_flights, frames_lidar_saw, score_classification
from pipeline.evaluation.methods import MethodName
from pipeline.learning.classify import UNKNOWN, flight_drones
from pipeline.learning.variant import classifier_params, classify
from pipeline.records import ScoreSummary
from pipeline.synth.config import preset_config
from pipeline.synth.flight import Pattern
from stages import cluster, extract, predict, synth
from stages import score as score_stage
from stages import train as train_stage
from stages.formats.models import load_variants
from stages.formats.shards import load_all, load_split
from stages.formats.trajectories import read_trajectory, trajectory_file
from stages.formats.tum import TRUTH_NAME, TUM_SUFFIX, method_file, read_tum

METHOD = "fusion_nll:smoother"
TINY = {"epochs": 2, "width": 32, "head_hidden": 16, "variants": {
    "fusion_paper": {}, "fusion_nll": {"radar_motion": True, "uncertainty": True, "reference_input": "range"},
    "drone_type": {"classifier": {"train_flights": ["*"], "epochs": 5}}}}


@pytest.fixture(scope="module")
def tiny_models(small_shards, tmp_path_factory) -> Path:
    models = tmp_path_factory.mktemp("models")
    for name in TINY["variants"]:
        train_stage.run(train_variant(TINY, name), small_shards, models / name, quiet=True)
    return models


def test_a_flight_without_ground_truth_gets_the_trajectory_score_gives_it(small_extracted, small_shards, tiny_models,
                                                                          tmp_path):
    """The M300 flight's sensor bag alone (its ground-truth bag left out) through extract,
    cluster with the trained filter and predict: the same trajectory as with ground truth."""
    bags = tmp_path / "bags"
    bags.mkdir()
    sensor = next(p for p in (small_extracted.parent / "bags").glob("*_m300.bag"))
    shutil.copy(sensor, bags / sensor.name)
    extract.run(ExtractParams(), [bags], tmp_path / "extracted", quiet=True)
    summary = cluster.run(ClusterParams(workers=1), tmp_path / "extracted", tmp_path / "shards", quiet=True,
                          filter_dir=small_shards / "filter")
    name = sensor.stem
    assert summary.sequences[name].frames_with_gt == 0
    result = predict.run(PredictParams(method=METHOD), ScoreParams(), tmp_path / "shards", tiny_models,
                         tmp_path / "out")
    assert result.flights[name].drone_type in ("mavic2", "mavic3", "phantom4", "m300")
    got = read_trajectory(trajectory_file(tmp_path / "out", name))
    reference = load_split(small_shards, "test")
    variants = load_variants(tiny_models)
    seqs = sequences_of(reference)
    (method,) = trajectory_methods(reference, seqs, training_prior(variants, "fusion_paper"), variants, ScoreParams(),
                                   wanted=MethodName.parse(METHOD))
    rows = seqs[name]
    assert got.column("stamp_ns").to_numpy().tolist() == reference.stamp_ns[rows].tolist()
    position = np.stack([got.column(f"{a}_m").to_numpy() for a in "xyz"], axis=1)
    np.testing.assert_allclose(position, method.position_m[rows], atol=1e-5)
    csv_rows = list(csv.reader((tmp_path / "out" / "mmaud_results.csv").open()))
    assert csv_rows[0] == ["Sequence", "Timestamp", "Position", "Classification"] and len(csv_rows) == len(rows) + 1
    assert (tmp_path / "out" / "plots" / f"{name}-trajectory.png").read_bytes()[:4] == b"\x89PNG"
    tum_stamps, tum_position = read_tum(trajectory_file(tmp_path / "out", name).with_suffix(TUM_SUFFIX))
    assert tum_stamps.tolist() == reference.stamp_ns[rows].tolist()  # every frame, the ns exactly
    np.testing.assert_array_equal(tum_position, position)  # the Parquet's float64, bit for bit


def _evo_ape_rmse(reference: Path, estimate: Path) -> float:
    """evo's APE, translation part, no alignment: what `evo_ape tum REF EST` prints as rmse."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref, est = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(reference)),
                                           file_interface.read_tum_trajectory_file(str(estimate)), max_diff=1e-3)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


@dataclass(frozen=True)
class Scored:
    summary: ScoreSummary
    out: Path  # score's OUT_DIR
    tum: Path
    metrics: Path
    report: Path


@pytest.fixture(scope="module")
def scored(small_shards, tiny_models, tmp_path_factory) -> Scored:
    root = tmp_path_factory.mktemp("scored")
    params = ScoreParams(classifier_flights=["*"])  # the tiny classifier trained on every flight
    summary = score_stage.run(params, small_shards, tiny_models, root / "score", tum_dir=root / "tum",
                              metrics_path=root / "score.json", report_path=root / "score.md")
    return Scored(summary, root / "score", root / "tum", root / "score.json", root / "score.md")


def test_evo_scores_the_tum_files_of_score_as_score_does(scored):
    """`score --tum-dir`: evo's APE on a test flight's truth and a method's track equals the
    position RMSE score computes over the same frames (score.json's figure within its rounding)."""
    import pyarrow.parquet as pq

    summary, tmp_path = scored.summary, scored.out.parent
    predictions = pq.read_table(tmp_path / "score" / "predictions.parquet")
    (flight,) = summary.test_sequences
    rows = np.flatnonzero((predictions.column("sequence").to_numpy(zero_copy_only=False) == flight)
                          & predictions.column("gt_valid").to_numpy(zero_copy_only=False))
    truth = np.stack([predictions.column(f"gt_{a}_m").to_numpy()[rows] for a in "xyz"], axis=1)
    checked = ["constant", "kalman:smoother", "candidates:tracker", f"{METHOD.split(':')[0]}:both", METHOD]
    for method in checked:
        track = np.stack([predictions.column(f"{method}.{a}_m").to_numpy()[rows] for a in "xyz"], axis=1)
        own = float(np.sqrt(np.mean(np.sum((track - truth) ** 2, axis=1))))
        evo = _evo_ape_rmse(method_file(tmp_path / "tum", flight, TRUTH_NAME), method_file(tmp_path / "tum", flight,
                                                                                           method))
        assert abs(evo - own) <= 1e-6, method
        assert abs(evo - summary.per_sequence[method][flight].position_rmse_m) <= 5e-5 + 1e-9, method
    assert len(list((tmp_path / "tum" / flight).glob("*.tum"))) == len(summary.methods) + 1  # + the truth


def test_view_writes_a_flight_foxglove_reads_as_the_shards_hold_it(small_shards, scored, tmp_path):
    """`view`'s MCAP read back with the mcap library and the file's own protobuf schemas: every
    topic, one message per frame, a frame's points, clusters, truth and track as the shards hold them."""
    import base64

    import pyarrow.parquet as pq

    from stages import view
    from stages.formats.flight_mcap import read_flight_mcap

    shards, predictions = small_shards, scored.out / "predictions.parquet"
    (flight,) = scored.summary.test_sequences

    methods = ["kalman:smoother", METHOD]
    summary = view.run(shards, tmp_path / "flight.mcap", flight, predictions, methods)
    got = read_flight_mcap(tmp_path / "flight.mcap")
    topics = ["/lidar/avia", "/lidar/mid360_kept", "/radar", "/clusters", "/truth", *(f"/track/{m}" for m in methods)]
    assert sorted(got) == sorted(topics) and summary.messages == {t: summary.frames for t in topics}
    batch = load_all(shards)
    idx = sequences_of(batch)[flight]
    assert [t for t, _ in got["/radar"]] == batch.stamp_ns[idx].tolist()
    full = (batch.cluster_count.numpy() > 0) & batch.gt_valid.numpy() & batch.radar_mask.numpy().any(1)
    k = int(np.argmax(full[idx]))  # a frame with clusters, truth and radar points
    i = idx[k]
    assert full[i]
    radar = got["/radar"][k][1]
    names = [f["name"] for f in radar["fields"]]
    assert names[:5] == ["x", "y", "z", "age_s", "doppler_mps"] and radar["frameId"] == "rig"
    packed = np.frombuffer(base64.b64decode(radar["data"]), dtype=[(n, "<f4") for n in names[:5]] +
                           [(n, "u1") for n in names[5:]])
    n_radar = int(batch.radar_mask[i].sum())
    np.testing.assert_array_equal(np.stack([packed[a] for a in "xyz"], axis=1), batch.radar_points[i, :n_radar].numpy())
    np.testing.assert_array_equal(packed["age_s"], batch.radar_age_s[i, :n_radar].numpy())
    entities = got["/clusters"][k][1]["entities"][0]
    probabilities = [float(t["text"].split()[-1]) for t in entities["texts"]]
    np.testing.assert_allclose(probabilities, batch.clusters[i, : int(batch.cluster_count[i]), 3].numpy(), atol=5e-3)
    truth = got["/truth"][k][1]["entities"][0]["spheres"][0]["pose"]["position"]
    np.testing.assert_allclose([truth[a] for a in "xyz"], batch.gt_position_m[i].numpy(), atol=1e-6)
    table = pq.read_table(predictions)
    row = np.flatnonzero((table.column("sequence").to_numpy(zero_copy_only=False) == flight)
                         & (table.column("stamp_ns").to_numpy() == batch.stamp_ns[i]))[0]
    track = got["/track/kalman:smoother"][k][1]["entities"][0]["spheres"][0]["pose"]["position"]
    expected = [table.column(f"kalman:smoother.{a}_m")[row].as_py() for a in "xyz"]
    np.testing.assert_allclose([track[a] for a in "xyz"], expected, atol=1e-9)
    # the smoother's own uncertainty: a +-2 sigma ellipsoid around its position; Kalman's forms carry none
    smoothed = got[f"/track/{METHOD}"][k][1]["entities"][0]["spheres"]
    sigma = [table.column(f"{METHOD}.std_{a}_m")[row].as_py() for a in "xyz"]
    assert len(smoothed) == 2 and min(sigma) > 0
    np.testing.assert_allclose([smoothed[1]["size"][a] for a in "xyz"], 4 * np.array(sigma), rtol=1e-12)
    assert len(got["/track/kalman:smoother"][k][1]["entities"][0]["spheres"]) == 1


def test_challenge_validation_folders_run_end_to_end_to_a_csv_with_predicted_classes(small_shards, tiny_models,
                                                                                    tmp_path):
    from tests.test_extract import _write_challenge

    _write_challenge(tmp_path / "challenge")
    shutil.rmtree(tmp_path / "challenge" / "train")  # only val/: no class/ and no ground truth
    extract.run(ExtractParams(), [tmp_path / "challenge"], tmp_path / "extracted", quiet=True)
    cluster.run(ClusterParams(workers=1, splits={"test": ["val-*"]}), tmp_path / "extracted", tmp_path / "shards",
                quiet=True, filter_dir=small_shards / "filter")
    queries = tmp_path / "queries.csv"
    queries.write_text("Sequence,Timestamp\nval-seq0001,1706255621.650227\nval-seq0001,1706255621.750227\n")
    summary = predict.run(PredictParams(method="candidates:smoother"), ScoreParams(), tmp_path / "shards",
                          tiny_models, tmp_path / "out", stamps_file=queries)
    rows = list(csv.reader((tmp_path / "out" / "mmaud_results.csv").open()))
    assert [r[:2] for r in rows[1:]] == [["val-seq0001", "1706255621.650227"], ["val-seq0001", "1706255621.750227"]]
    classes = {r[3] for r in rows[1:]}
    # a predicted type, not "no label" (-1): the tiny classifier has one training flight per type, so
    # no held-out flight can be measured for novelty and nothing is unknown
    assert summary.flights["val-seq0001"].drone_type != UNKNOWN
    assert len(classes) == 1 and int(classes.pop()) == DEFAULT_CLASS_IDS[str(summary.flights["val-seq0001"].drone_type)]


def test_cluster_refuses_to_train_a_filter_without_a_training_split(small_extracted, tmp_path):
    from pipeline.errors import ConfigError

    with pytest.raises(ConfigError, match="--filter"):
        cluster.run(ClusterParams(workers=1, splits={"test": ["*"]}), small_extracted, tmp_path / "shards", quiet=True)


@pytest.fixture(scope="module")
def two_types(tmp_path_factory) -> Path:
    """Two flights each of a Mavic 3 and an M300, near the rig, 10 s each: shards of all four."""
    root = tmp_path_factory.mktemp("types")
    world = preset_config(Preset.demo, duration_s=10.0)
    template = world.flights[0]
    flights = tuple(replace(template, name=f"2023-08-24-1{i}-00-00_{d}", drone=d, split="train",
                            start_ns=template.start_ns + i * 3_600_000_000_000, pattern=Pattern.close_hover)
                    for i, d in enumerate(("mavic3", "m300", "mavic3", "m300")))
    world = replace(world, flights=flights, gt=replace(world.gt, start_delay_s=0.5, end_early_s=0.5, gap_s=0.5))
    synth.run_world(world, root / "bags", fmt=BagFormat.ros1, compression=Compression.none, workers=2, quiet=True)
    extract.run(ExtractParams(workers=1), [root / "bags"], root / "extracted", quiet=True)
    cluster.run(ClusterParams(workers=1, splits={"train": ["*"]}, filter=ClusterFilterParams(epochs=10)),
                root / "extracted", root / "shards", quiet=True)
    return root / "shards"


def test_the_classifier_tells_a_large_drone_from_a_small_one_on_held_out_flights(two_types, tmp_path):
    """A M300 (0.45 m^2, <= 5 m/s) and a Mavic 3 (0.10 m^2, <= 10 m/s), one flight each to
    train on and one each to test on. The figure is reported; the bar is only "above chance"."""
    section = {"variants": {"types": {"classifier": {
        "classes": ["mavic3", "m300"], "train_flights": ["*-10-00-00_*", "*-11-00-00_*"],
        "test_flights": ["*-12-00-00_*", "*-13-00-00_*"]}}}}
    train_stage.run(train_variant(section, "types"), two_types, tmp_path / "types", quiet=True)
    (classifier,) = load_variants(tmp_path)
    batch, params = load_all(two_types), classifier_params(classifier.record)
    flights = classifier_test_flights(batch, params)
    typed_flights = classify(classifier, batch, flights)
    scores = score_classification({n: typed_flights[n].result for n in flights}, flight_drones(batch), params,
                                  ScoreParams().bootstrap, {n: frames_lidar_saw(batch, r) for n, r in flights.items()},
                                  None, params.train_flights)
    print(f"two-type classifier: flights {scores.predicted}, frame accuracy {scores.frame_accuracy} "
          f"{scores.frame_accuracy_ci95}")
    assert scores.frame_accuracy_ci95[0] > scores.chance_accuracy
    assert scores.predicted == scores.test_flights
    # score can take it to other flights (recordings it never saw): here all four
    everything, _ = score_stage._classification(classifier, batch, {}, ScoreParams(classifier_flights=["*"]))
    assert sorted(everything.test_flights) == sorted(set(batch.sequence.tolist()))
    assert classifier_params(classifier.record).mid360_min_hits == HdbscanParams().min_cluster_size


class _Tables(HTMLParser):
    """Every <table> of a page as rows of cell texts."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: list[list[list[str]]] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list) -> None:
        if tag == "table":
            self.tables.append([])
        elif tag == "tr" and self.tables:
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "th") and self._cell is not None:
            self.tables[-1][-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)


# collects what the page's scripts report as errors, and writes them into the DOM once it has loaded
ERROR_PROBE = """<script>
window.__errors = [];
window.addEventListener("error", e => window.__errors.push(String(e.message)));
window.addEventListener("unhandledrejection", e => window.__errors.push(String(e.reason)));
const __consoleError = console.error;
console.error = (...args) => { window.__errors.push(args.join(" ")); __consoleError(...args); };
window.addEventListener("load", () => setTimeout(() => {
  const out = document.createElement("pre"); out.id = "console-errors";
  out.textContent = JSON.stringify(window.__errors); document.body.appendChild(out);
}, 2000));
</script>"""
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _chromium(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                           "--enable-unsafe-swiftshader", "--enable-logging=stderr", "--v=0",
                           "--virtual-time-budget=15000", "--window-size=1400,2400", *args],
                          capture_output=True, text=True, timeout=120, check=True)


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium not installed (scripts/setup.sh installs it as root)")
def test_the_html_report_loads_in_a_browser_with_its_plots_and_score_json_numbers(scored, tmp_path):
    """metrics/score.html in headless Chromium: no script error, a rendered plot per figure, a
    screenshot that is not blank, nothing fetched from the network, and the every-method table's
    numbers equal to score.json's."""
    from PIL import Image

    from stages import report

    page = tmp_path / "score.html"
    report.run(scored.metrics, scored.report, scored.out / "predictions.parquet", page)
    text = page.read_text()
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=\"?https?:", text)  # self-contained
    probed = tmp_path / "probed.html"
    probed.write_text(text.replace("<head>", "<head>" + ERROR_PROBE, 1))
    run = _chromium("--dump-dom", probed.as_uri())
    dom = run.stdout
    errors = re.search(r'<pre id="console-errors">(.*?)</pre>', dom, re.S)
    assert errors is not None and json.loads(html.unescape(errors.group(1))) == []
    assert "Uncaught" not in run.stderr
    flights = scored.summary.test_sequences
    for k in range(len(flights)):  # plotly drew both figures of every flight (the 3-D one with WebGL)
        for kind in ("trajectory", "error"):
            figure = re.search(rf'<div id="{kind}-{k}".*?</div></div></div>', dom, re.S)
            assert figure is not None and 'class="main-svg"' in figure.group(0), (kind, k)
    assert dom.count("<canvas") >= len(flights)
    parser = _Tables()
    parser.feed(dom)
    every = next(t for t in parser.tables if t[0][:4] == ["method", "kind", "causal", "position RMSE m [95 % CI]"])
    methods = scored.summary.methods
    assert {row[0] for row in every[1:]} == set(methods)
    column = {head: k for k, head in enumerate(every[0])}
    for row in every[1:]:
        name, rmse, median = row[0], row[column["position RMSE m [95 % CI]"]], row[column["median m"]]
        r = methods[name]
        assert rmse == f"{r.position_rmse_m:.2f} [{r.position_rmse_ci95_lo_m:.2f}, {r.position_rmse_ci95_hi_m:.2f}]"
        assert median == f"{r.position_median_m:.2f}"
    shot = tmp_path / "page.png"
    _chromium(f"--screenshot={shot}", page.as_uri())
    image = Image.open(shot).convert("RGB")
    assert len(image.getcolors(maxcolors=1 << 20) or []) > 200  # text, tables and plot colours, not a blank page
