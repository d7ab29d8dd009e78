"""`report`'s page: metrics/score.html, one self-contained file (no network when it is viewed).

The report's Markdown (metrics/score.md: verdict and tables, every number from score.json)
rendered to HTML by Python-Markdown, then per test flight an interactive 3-D plot of the truth
and the shown methods' tracks and a plot of their errors over time (plotly, its JavaScript
embedded once). Element ids are fixed, so the same inputs give the same bytes.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import ConfigError
from stages.formats.atomic import write_bytes_atomic

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1280px; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: left; }
th { background: #f3f3f3; }
code { font-size: 0.95em; }
.flight { display: grid; grid-template-columns: 1fr 1fr; gap: 1em; }
"""


@dataclass(frozen=True)
class FlightPlot:
    """One test flight: seconds from its first frame, the truth (NaN where none), the shown tracks."""

    name: str
    t_s: np.ndarray
    truth_m: np.ndarray  # (n, 3)
    tracks_m: dict[str, np.ndarray]  # method -> (n, 3)


def _libraries() -> tuple[Any, Any, Any]:
    try:
        import markdown
        import plotly
        import plotly.graph_objects as go
    except ImportError as err:
        raise ConfigError("the HTML report needs plotly and markdown: pip install -e '.[view]'") from err
    return markdown, plotly, go


def page_html(report_markdown: str, flights: list[FlightPlot]) -> str:
    markdown, plotly, go = _libraries()
    body = markdown.markdown(report_markdown, extensions=["tables"])
    parts = ["<!doctype html>", '<html lang="en"><head><meta charset="utf-8">', "<title>mmaud-pipe score</title>",
             f"<style>{STYLE}</style>", f"<script>{plotly.offline.get_plotlyjs()}</script>", "</head><body>",
             body, "<h2>Flights</h2>"]
    for k, flight in enumerate(flights):
        parts.append(f'<h3 id="flight-{k}">{html.escape(flight.name)}</h3><div class="flight">')
        for kind, figure in (("trajectory", _trajectory(go, flight)), ("error", _errors(go, flight))):
            parts.append(figure.to_html(full_html=False, include_plotlyjs=False, div_id=f"{kind}-{k}",
                                        config={"responsive": True}))
        parts.append("</div>")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_page(path: Path, report_markdown: str, flights: list[FlightPlot]) -> None:
    write_bytes_atomic(path, page_html(report_markdown, flights).encode())


TRUTH_COLOUR = "#222222"
COLOURS = ("#1f77b4", "#ff7f0e", "#d62728", "#9467bd", "#2ca02c", "#8c564b", "#e377c2", "#17becf")  # a method keeps one


def _values(column: np.ndarray) -> list[float | None]:
    """JSON values, None (a gap in the line) where there is no finite number."""
    return [float(v) if np.isfinite(v) else None for v in column]


def _line3d(go: Any, name: str, xyz: np.ndarray, width: int, colour: str) -> Any:
    return go.Scatter3d(x=_values(xyz[:, 0]), y=_values(xyz[:, 1]), z=_values(xyz[:, 2]), mode="lines", name=name,
                        line={"width": width, "color": colour}, connectgaps=False)


def _trajectory(go: Any, flight: FlightPlot) -> Any:
    traces = [_line3d(go, "truth", flight.truth_m, 6, TRUTH_COLOUR)] + [
        _line3d(go, m, p, 3, COLOURS[k % len(COLOURS)]) for k, (m, p) in enumerate(flight.tracks_m.items())]
    layout = {"title": {"text": f"{flight.name}: positions (rig frame, m)"}, "height": 520,
              "margin": {"l": 0, "r": 0, "t": 40, "b": 0}, "legend": {"orientation": "h"},
              "scene": {"xaxis": {"title": {"text": "x m"}}, "yaxis": {"title": {"text": "y m"}},
                        "zaxis": {"title": {"text": "z m"}}, "aspectmode": "data"}}
    return go.Figure(data=traces, layout=layout)


def _errors(go: Any, flight: FlightPlot) -> Any:
    traces = []
    for k, (method, track) in enumerate(flight.tracks_m.items()):
        error = np.linalg.norm(track - flight.truth_m, axis=1)
        traces.append(go.Scatter(x=flight.t_s.tolist(), y=_values(error),
                                 mode="lines", name=method, connectgaps=False,
                                 line={"color": COLOURS[k % len(COLOURS)]}))
    layout = {"title": {"text": f"{flight.name}: 3-D position error"}, "height": 520,
              "xaxis": {"title": {"text": "s from the first frame"}},
              "yaxis": {"title": {"text": "error m"}, "type": "log"}, "legend": {"orientation": "h"}}
    return go.Figure(data=traces, layout=layout)
