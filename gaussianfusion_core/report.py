"""The flight report: one self-contained HTML page per flight, and an index of flights.

A page is read from a flight's products folder (``<products root>/<flight>/<asset>/…``, the layout
the products are written in) and holds, in this order: the inputs, the registration verdicts
with residual histograms and maps, the integration tables, the change map, the clustering table
with plan views, the UMAP / t-SNE projections, the renders with the held-out PSNR table, the
per-stage costs, an interactive 3D view and links to every product file. Figures are embedded as
PNG data URIs and the 3D view carries plotly's library inline, so the page opens from
``file://`` with no server and no network.

Values that are unknown stay unknown: a product a flight did not make is named as such, a point
with no colour or temperature is drawn grey and said so, never black or 0.
"""

from __future__ import annotations

import base64
import functools
import html
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pandas as pd

from gaussianfusion_core.cloud import PointCloud
from gaussianfusion_core.errors import InputError

#: Points drawn in the 3D view (a seeded sample of the fused cloud) and splat centres beside them:
#: about 4 MB of page for both, plus plotly's 4.8 MB library.
VIEW_POINTS = 60_000
VIEW_SPLATS = 30_000
#: The grey of a point whose value is unknown (no colour, no temperature, no residual).
UNKNOWN_GREY = "#9a9a9a"
MODALITY_FILES = ("lidar", "rgb", "thermal")


@dataclass(frozen=True)
class Section:
    """One part of a page: its anchor (``registration``), heading and HTML body."""

    anchor: str
    title: str
    body: str


@dataclass(frozen=True)
class FlightPage:
    """What the page of one flight is made of (``sections`` in order, then the 3D view)."""

    flight_id: str
    title: str
    sections: tuple[Section, ...]
    summary: dict[str, str]


# ----------------------------------------------------------------------------------------------
# HTML pieces


def escape(text: object) -> str:
    return html.escape(str(text), quote=True)


def table_html(frame: pd.DataFrame, caption: str = "", digits: int = 4) -> str:
    """A table with its caption; floats to ``digits`` significant digits, NaN shown as "—"
    (undefined), never as 0."""
    if frame.empty:
        return f"<p class='note'>{escape(caption)}: no rows.</p>"

    def cell(value: object) -> str:
        if isinstance(value, (float, np.floating)):
            return "—" if not np.isfinite(value) else f"{value:.{digits}g}"
        return escape(value)

    head = "".join(f"<th>{escape(column)}</th>" for column in frame.columns)
    rows = "".join("<tr>" + "".join(f"<td>{cell(value)}</td>" for value in row) + "</tr>"
                   for row in frame.itertuples(index=False))
    caption_html = f"<caption>{escape(caption)}</caption>" if caption else ""
    return f"<div class='table'><table>{caption_html}<thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table></div>"


#: A figure larger than this (bytes) is embedded with a 256-colour palette (about 4× smaller for
#: the plan views of 60,000 points); the product file it came from stays full colour.
COMPACT_ABOVE = 150_000


def compact_png(png: bytes) -> bytes:
    """``png`` as a 256-colour PNG (an octree palette, zlib's default level) when that is smaller,
    else as it is (median cut with zlib's best level took 0.65 s for autzen's eight clustering and
    projection figures, this 0.10 s, and its output is 4 % smaller)."""
    if len(png) <= COMPACT_ABOVE:
        return png
    from PIL import Image

    with Image.open(io.BytesIO(png)) as image:
        buffer = io.BytesIO()
        image.convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE).save(buffer, format="PNG")
    return buffer.getvalue() if buffer.tell() < len(png) else png


def figure_html(png: bytes, caption: str) -> str:
    """A PNG embedded as a data URI (``compact_png``), with its caption."""
    data = base64.b64encode(compact_png(png)).decode("ascii")
    return (f"<figure><img alt='{escape(caption)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def note_html(text: str) -> str:
    return f"<p class='note'>{escape(text)}</p>"


def gallery_html(items: Sequence[tuple[bytes, str]], summary: str | None = None) -> str:
    """Figures side by side; folded under ``summary`` when given."""
    body = "<div class='gallery'>" + "".join(figure_html(png, caption) for png, caption in items) + "</div>"
    return f"<details><summary>{escape(summary)}</summary>{body}</details>" if summary else body


# ----------------------------------------------------------------------------------------------
# Figures made for the page


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(figure) -> bytes:
    plt = _pyplot()
    buffer = io.BytesIO()
    figure.tight_layout()
    figure.savefig(buffer, format="png", dpi=100)
    plt.close(figure)
    return buffer.getvalue()


def histogram_png(values: np.ndarray, title: str, unit: str = "m", bins: int = 60) -> bytes:
    """Histogram of the finite ``values`` (N,), with their count and median in the title."""
    plt = _pyplot()
    finite = np.asarray(values, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    figure, axis = plt.subplots(figsize=(6, 3.2))
    if len(finite):
        axis.hist(finite, bins=bins, color="#3b6ea8")
        axis.set_title(f"{title}: {len(finite):,} points, median {np.median(finite):.4g} {unit}", fontsize=10)
    else:
        axis.set_title(f"{title}: no finite values", fontsize=10)
    axis.set_xlabel(unit)
    axis.set_ylabel("points")
    return _png(figure)


def scalar_map_png(cloud: PointCloud, values: np.ndarray, title: str, unit: str, *, symmetric: bool = False,
                   max_points: int = 200_000, seed: int = 0) -> bytes:
    """Plan view (seen from above) of ``values`` (N,) on ``cloud``; NaN points grey; a diverging
    colour map centred on 0 when ``symmetric`` (signed change distances)."""
    plt = _pyplot()
    index = sample_index(len(cloud), max_points, seed)
    xyz, shown = cloud.xyz[index], np.asarray(values, dtype=np.float64)[index]
    order = np.argsort(xyz[:, 2])
    xyz, shown = xyz[order], shown[order]
    known = np.isfinite(shown)
    figure, axis = plt.subplots(figsize=(6.5, 5.5))
    marker = float(np.clip(300_000 / max(len(xyz), 1), 0.3, 12))
    axis.scatter(xyz[~known, 0], xyz[~known, 1], c=UNKNOWN_GREY, s=marker, linewidths=0)
    if known.any():
        limit = float(np.nanpercentile(np.abs(shown[known]), 98)) or 1.0
        scale = dict(cmap="RdBu_r", vmin=-limit, vmax=limit) if symmetric else dict(cmap="viridis")
        image = axis.scatter(xyz[known, 0], xyz[known, 1], c=shown[known], s=marker, linewidths=0, **scale)
        figure.colorbar(image, ax=axis, shrink=0.8, label=unit)
    axis.set_aspect("equal")
    axis.set_title(f"{title}" + (" (grey: undefined)" if (~known).any() else ""), fontsize=10)
    axis.set_xlabel(f"x − {cloud.origin[0]:.0f}")
    axis.set_ylabel(f"y − {cloud.origin[1]:.0f}")
    return _png(figure)


def sample_index(count: int, limit: int, seed: int = 0) -> np.ndarray:
    """At most ``limit`` indices of ``count`` points, a seeded sample in increasing order."""
    if count <= limit:
        return np.arange(count)
    return np.sort(np.random.default_rng(seed).choice(count, limit, replace=False))


# ----------------------------------------------------------------------------------------------
# The interactive 3D view


def _hex(rgb: np.ndarray) -> list[str]:
    """(N, 3) float 0–1 colours, NaN rows grey, as ``#rrggbb`` strings."""
    rgb = np.asarray(rgb, dtype=np.float64)
    unknown = ~np.isfinite(rgb).all(axis=1)
    codes = np.round(np.clip(np.nan_to_num(rgb), 0, 1) * 255).astype(np.int64)
    packed = (codes[:, 0] << 16) | (codes[:, 1] << 8) | codes[:, 2]
    strings = np.char.add("#", np.char.zfill(np.char.lower(np.char.mod("%x", packed)).astype(str), 6))
    strings[unknown] = UNKNOWN_GREY
    return strings.tolist()


def rgb_colours(cloud: PointCloud) -> np.ndarray | None:
    """The cloud's own colour (N, 3), or None when it has none."""
    if not all(name in cloud.attrs for name in ("red", "green", "blue")):
        return None
    return np.column_stack([cloud.attrs[name] for name in ("red", "green", "blue")]).astype(np.float64)


def scalar_colours(values: np.ndarray, colour_map: str = "inferno", symmetric: bool = False) -> tuple[np.ndarray, str]:
    """(N, 3) colours of ``values`` (N,) through a colour map (NaN stays NaN, drawn grey) and the
    range they span, for the button's label."""
    cmap = _pyplot().get_cmap(colour_map)
    values = np.asarray(values, dtype=np.float64)
    known = np.isfinite(values)
    if not known.any():
        return np.full((len(values), 3), np.nan), "no values"
    low, high = np.percentile(values[known], [2, 98])
    if symmetric:
        high = max(abs(low), abs(high)) or 1.0
        low = -high
    span = (high - low) or 1.0
    colours = cmap(np.clip((values - low) / span, 0, 1))[:, :3]
    colours[~known] = np.nan
    return colours, f"{low:.3g} to {high:.3g}"


def categorical_colours(codes: np.ndarray) -> np.ndarray:
    """(N, 3) colours of integer labels (tab20, as the plan views); −1 (noise) grey."""
    codes = np.asarray(codes).astype(np.int64)
    colours = _pyplot().get_cmap("tab20")(np.mod(codes, 20))[:, :3]
    colours[codes < 0] = 0.6
    return colours


def point_view_html(xyz: np.ndarray, colourings: dict[str, np.ndarray], splats: tuple[np.ndarray, np.ndarray] | None,
                    title: str) -> str:
    """A plotly WebGL view of points ``xyz`` (N, 3, local metres) with one button per entry of
    ``colourings`` (label → (N, 3) float 0–1 colours, NaN grey) and, when ``splats`` (centres
    (M, 3) in the same frame, colours (M, 3)) is given, a button showing the splat centres in
    their colours. The first colouring is shown first. plotly's library is inlined.

    The figure is written as plotly's JSON directly (``validate=False``): plotly's validation of
    every colour string of every button costs seconds at 60,000 points and checks nothing ours."""
    import plotly.io

    if not colourings:
        raise ValueError("point_view_html needs at least one colouring")
    labels = list(colourings)
    point_colours = {label: _hex(colours) for label, colours in colourings.items()}

    def trace(points: np.ndarray, colours: list[str], name: str, size: float, visible: bool) -> dict:
        rounded = np.round(np.asarray(points, dtype=np.float64), 3)  # mm: the view needs no more
        return {"type": "scatter3d", "mode": "markers", "name": name, "visible": visible, "hoverinfo": "skip",
                "x": rounded[:, 0].tolist(), "y": rounded[:, 1].tolist(), "z": rounded[:, 2].tolist(),
                "marker": {"size": size, "color": colours}}

    data = [trace(xyz, point_colours[labels[0]], "points", 1.6, True)]
    traces = [0] + ([1] if splats is not None else [])
    buttons = [{"label": label, "method": "update",
                "args": [{"visible": [True] + ([False] if splats is not None else []),
                          "marker.color": [point_colours[label]] + ([None] if splats is not None else [])}, {}, traces]}
               for label in labels]
    if splats is not None:
        centres, colours = splats
        data.append(trace(centres, _hex(colours), "splats", 2.2, False))
        buttons.append({"label": "splats (centres, splat colour)", "method": "update",
                        "args": [{"visible": [False, True]}, {}, traces]})
    layout = {"title": {"text": title, "font": {"size": 13}}, "height": 640, "showlegend": False,
              "margin": {"l": 0, "r": 0, "t": 40, "b": 0},
              "scene": {"aspectmode": "data", "xaxis": {"title": {"text": "x (m)"}},
                        "yaxis": {"title": {"text": "y (m)"}}, "zaxis": {"title": {"text": "z (m)"}}},
              "updatemenus": [{"type": "buttons", "direction": "right", "x": 0, "y": 1.0, "xanchor": "left",
                               "yanchor": "bottom", "showactive": True, "buttons": buttons}]}
    return plotly.io.to_html({"data": data, "layout": layout}, full_html=False, include_plotlyjs=True,
                             div_id="view3d", validate=False, config={"displaylogo": False, "responsive": True})


# ----------------------------------------------------------------------------------------------
# The page of one flight, read from its products


def _read_table(path: Path) -> pd.DataFrame | None:
    return pd.read_parquet(path) if path.is_file() else None


def _read_cloud(path: Path) -> PointCloud | None:
    """The cloud at ``path`` (None when there is none), read once per version of the file: the
    registration section and the 3D view both read the aligned clouds."""
    if not path.is_file():
        return None
    status = path.stat()
    return _read_cloud_version(path, status.st_mtime_ns, status.st_size)


@functools.lru_cache(maxsize=4)
def _read_cloud_version(path: Path, mtime_ns: int, size: int) -> PointCloud:
    from gaussianfusion_core.io import read_cloud

    return read_cloud(path)


def _modality_files(folder: Path) -> list[Path]:
    return [folder / f"{name}.laz" for name in MODALITY_FILES if (folder / f"{name}.laz").is_file()]


def _crs_name(cloud: PointCloud) -> str:
    if not cloud.crs:
        return "none (no CRS in the file)"
    try:
        from pyproj import CRS

        crs = CRS.from_wkt(cloud.crs)
        epsg = crs.to_epsg()
        return f"{crs.name}" + (f" (EPSG:{epsg})" if epsg else "")
    except Exception:  # an unusual WKT is still shown, only less briefly
        return cloud.crs[:80]


def inputs_section(products: Path) -> Section:
    """Each modality the flight brought: points, attributes, CRS, extent (from ``sensor_clouds``)."""
    rows, attributes = [], []
    for path in _modality_files(products / "sensor_clouds"):
        cloud = _read_cloud(path)
        extent = np.ptp(cloud.xyz, axis=0) if len(cloud) else np.full(3, np.nan)
        rows.append({"modality": path.stem, "points": len(cloud), "CRS": _crs_name(cloud),
                     "extent x × y × z (m)": " × ".join(f"{value:.1f}" for value in extent),
                     "origin": ", ".join(f"{value:.0f}" for value in cloud.origin),
                     "temperature °C": _range(cloud.attrs.get("temperature")),
                     "colour": "yes" if rgb_colours(cloud) is not None else "no"})
        attributes.append(f"{path.stem} attributes: {', '.join(sorted(cloud.attrs))}.")
    body = table_html(pd.DataFrame(rows), "modalities read (sensor_clouds)") + "".join(map(note_html, attributes))
    for path in sorted((products / "sensor_clouds").glob("*_frames.parquet")):
        frames = pd.read_parquet(path)
        body += note_html(f"{path.stem.removesuffix('_frames')}: {len(frames)} frames reconstructed by SfM "
                          f"(sensor_clouds/{path.name}).")
    return Section("inputs", "Inputs", body)


def _range(values: np.ndarray | None) -> str:
    if values is None:
        return "—"
    finite = np.asarray(values, dtype=np.float64)
    finite = finite[np.isfinite(finite)]
    return f"{finite.min():.1f} to {finite.max():.1f}" if len(finite) else "none known"


def registration_section(products: Path) -> Section:
    """Each modality's verdict, fitness and residuals (``aligned_clouds``), with a histogram and a
    plan map of the per-point residual where registration ran."""
    folder = products / "aligned_clouds"
    records_path = folder / "registration.json"
    records = json.loads(records_path.read_text()) if records_path.is_file() else {}
    rows, figures = [], []
    for path in _modality_files(folder):
        record = records.get(path.stem, {}) if isinstance(records, dict) else {}
        cloud = _read_cloud(path)
        if record:
            rows.append({"modality": path.stem, "verdict": record["verdict"], "reason": record.get("reason", ""),
                         "fitness": record.get("fitness"), "inlier RMSE (m)": record.get("inlier_rmse"),
                         "rotation (°)": record.get("rotation_degrees"), "coarse": record.get("coarse"),
                         "fine": record.get("fine"), "points": len(cloud)})
        else:
            rows.append({"modality": path.stem, "verdict": "reference frame (not registered)", "points": len(cloud)})
        if "residual" in cloud.attrs:
            figures.append((histogram_png(cloud.attrs["residual"], f"{path.stem} residual"),
                            f"{path.stem}: residual histogram"))
            figures.append((scalar_map_png(cloud, cloud.attrs["residual"], f"{path.stem} residual", "m"),
                            f"{path.stem}: residual map (seen from above)"))
    body = table_html(pd.DataFrame(rows), "registration to the reference frame (aligned_clouds)")
    if not figures:
        body += note_html("No modality was registered onto another (one modality, or all read in the reference "
                          "frame): there are no residuals to show.")
    return Section("registration", "Registration", body + gallery_html(figures))


def integration_section(products: Path) -> Section:
    """The integration tables (``integration_metrics``), one per batch (pairwise, compound)."""
    table = _read_table(products / "integration_metrics" / "integration_metrics.parquet")
    if table is None:
        return Section("integration", "Integration", note_html("integration_metrics was not made."))
    if "batch" not in table:
        return Section("integration", "Integration", table_html(table, "integration metrics"))
    body = "".join(table_html(rows.drop(columns="batch"), f"{batch} batch: cloud 1 vs cloud 2")
                   for batch, rows in table.groupby("batch", sort=False))
    return Section("integration", "Integration", body)


def change_section(products: Path) -> Section:
    """The M3C2 change map and its histogram (``change_distances``), where there is a previous epoch."""
    cloud = _read_cloud(products / "change_distances" / "change_distances.laz")
    distance = None if cloud is None else cloud.attrs.get("distance")
    if cloud is None or not len(cloud) or distance is None:
        return Section("change", "Change (M3C2)", note_html(
            "No change distances: the flight has no previous epoch (change_distances is empty)."))
    body = gallery_html([(scalar_map_png(cloud, distance, "M3C2 distance", "m", symmetric=True),
                          "M3C2 distance per core point (seen from above; grey: undefined)"),
                         (histogram_png(distance, "M3C2 distance"), "M3C2 distance histogram")])
    significant = cloud.attrs.get("significant")
    if significant is not None:
        defined = np.isfinite(np.asarray(distance, dtype=np.float64))
        body += note_html(f"{int(np.asarray(significant)[defined].astype(bool).sum()):,} of {int(defined.sum()):,} "
                          "defined core points change by more than their level of detection.")
    return Section("change", "Change (M3C2)", body)


def clustering_section(products: Path) -> Section:
    """The clustering table (scores joined with costs) and the plan views of every encoder ×
    clusterer, beside the ASPRS classification they are scored against."""
    scores = _read_table(products / "clustering_metrics" / "clustering_metrics.parquet")
    costs = _read_table(products / "clustering_metrics" / "timing.parquet")
    if scores is None:
        return Section("clustering", "Clustering", note_html("clustering_metrics was not made."))
    if costs is not None and len(costs) == len(scores):
        scores = pd.concat([scores, costs.drop(columns=[c for c in costs if c in scores])], axis=1)
    body = table_html(scores, "encoder × clusterer: internal scores, scores against the classification, costs")
    views = sorted((products).glob("clusters_*/plan_view.png"))
    body += gallery_html([(path.read_bytes(), path.parent.name.removeprefix("clusters_").replace("_", " "))
                          for path in views],
                         f"plan views of the {len(views)} clusterings (cluster | ASPRS classification)")
    return Section("clustering", "Clustering", body)


def projections_section(products: Path) -> Section:
    views = sorted(products.glob("projections_*/projections.png"))
    if not views:
        return Section("projections", "UMAP and t-SNE", note_html("No projections were made."))
    return Section("projections", "UMAP and t-SNE", gallery_html(
        [(path.read_bytes(), path.parent.name.removeprefix("projections_")) for path in views],
        f"UMAP and t-SNE of the {len(views)} embeddings"))


def renders_section(products: Path) -> Section:
    """The contact sheet and renders, and the held-out PSNR / SSIM table (``render_metrics``)."""
    folder = products / "renders"
    pictures = sorted(folder.glob("*.png"))
    body = ""
    sheet = folder / "contact_sheet.png"
    if sheet.is_file():
        body += figure_html(sheet.read_bytes(), "contact sheet: every render")
    others = [path for path in pictures if path != sheet]
    if others:
        body += gallery_html([(path.read_bytes(), path.stem) for path in others], f"the {len(others)} renders")
    metrics = _read_table(products / "render_metrics" / "render_metrics.parquet")
    if metrics is not None and len(metrics):
        body += table_html(metrics, "held-out frames: PSNR (dB), SSIM and coverage before and after optimisation")
    else:
        body += note_html("No posed frames: there is no held-out PSNR for this flight (renders are from "
                          "synthetic nadir and oblique views).")
    summary = products / "splats_optimised" / "summary.json"
    if summary.is_file():
        note = json.loads(summary.read_text()).get("note")
        if note:
            body += note_html(f"splats_optimised: {note}")
    return Section("renders", "Splats and renders", body or note_html("No renders were made."))


#: The tiled products whose plan views the tiled section shows, in the order of the method.
TILED_VIEWS = ("lidar_tiles", "fused_tiles", "fused_*_tiles", "tiled_orthomosaic", "tiled_clusters_*",
               "previous_epoch_tiles", "tiled_change_distances")


def tiled_section(products: Path) -> Section:
    """A tiled flight's products (``[tiles] size`` > 0), read from their small files only (plan
    views, tables and records, never the tiles): the tiling, the registration measured in tiles,
    the plan views, the clusterings' scores and projections, M3C2's counts, the renders through the
    frames and their held-out scores."""
    title = "Tiles (flights larger than memory)"
    index = products / "lidar_tiles" / "tiles.json"
    if not index.is_file():
        return Section("tiles", title, note_html("The flight is not tiled ([tiles] size is 0): every stage took "
                                                 "it whole."))
    record = json.loads(index.read_text())
    body = note_html(f"{record['points']:,} LiDAR points in {len(record['tiles'])} tiles of {record['grid']['size']:g} "
                     f"with halos of {record['grid']['halo']:g} (CRS units).")
    metrics = products / "tiled_integration_metrics" / "integration_metrics.csv"
    if metrics.is_file():
        body += table_html(pd.read_csv(metrics), "registration and pairwise rows measured in tiles: cloud 1 vs cloud 2, "
                                                 "exact within the halo (reach); — where points lie beyond it")
    figures = [figure for modality, cloud in _tiled_residual_samples(products).items() for figure in (
        (histogram_png(cloud.attrs["residual"], f"{modality} residual (seeded sample)"),
         f"{modality}: residual histogram ({len(cloud):,} sampled points, unknown past the halo left out)"),
        (scalar_map_png(cloud, cloud.attrs["residual"], f"{modality} residual (seeded sample)", "m"),
         f"{modality}: residual map of the sample (seen from above)"))]
    if figures:
        body += gallery_html(figures, "registration residuals in tiles: each sampled point's distance to the "
                                      "nearest LiDAR point (tiled_integration_metrics)")
    views = [path for pattern in TILED_VIEWS for path in sorted(products.glob(f"{pattern}/plan_view.png"))]
    if views:
        body += gallery_html([(path.read_bytes(), path.parent.name.replace("_", " ")) for path in views],
                             f"plan views of the {len(views)} tiled products (seeded samples)")
    scores = products / "tiled_clustering_metrics" / "clustering_metrics.csv"
    if scores.is_file():
        table, costs = pd.read_csv(scores), products / "tiled_clustering_metrics" / "timing.csv"
        if costs.is_file():
            table = table.merge(pd.read_csv(costs), on=["encoder", "clusterer"])
        body += table_html(table, "the clusterings in tiles: internal scores (the silhouette on a seeded sample), "
                                  "scores against the classes, costs")
    projections = sorted(products.glob("tiled_projections_*/projections.png"))
    if projections:
        body += gallery_html([(path.read_bytes(), path.parent.name.removeprefix("tiled_projections_"))
                              for path in projections], f"UMAP and t-SNE of the {len(projections)} tiled embeddings")
    change = products / "tiled_change_distances" / "change.json"
    if change.is_file():
        counts = json.loads(change.read_text())
        defined = counts["points"] - counts["undefined"]
        body += note_html(f"M3C2 in tiles: {counts['points']:,} core points, {defined:,} defined, "
                          f"{counts['significant']:,} change by more than their level of detection "
                          "(with few points a side that level flags 11–20 % of unchanged cores: read it where "
                          "both counts are 8 or more).")
    sheet = products / "tiled_renders" / "contact_sheet.png"
    if sheet.is_file():
        body += figure_html(sheet.read_bytes(), "the tiled splats through the frames' cameras")
    scores = products / "tiled_render_metrics" / "render_metrics.csv"
    if scores.is_file():
        body += table_html(pd.read_csv(scores), "held-out frames, splats fitted tile by tile: PSNR (dB) and SSIM")
    return Section("tiles", title, body)


def costs_section(stage_costs: pd.DataFrame | None) -> Section:
    """Seconds, peak RAM and points/s of every stage (from the run records the caller passes)."""
    if stage_costs is None or stage_costs.empty:
        return Section("costs", "Per-stage costs", note_html("No run records of this flight were found."))
    return Section("costs", "Per-stage costs", table_html(
        stage_costs, "each asset's last materialization: seconds, peak resident memory of its step, points/s"))


def view_section(products: Path, seed: int = 0) -> Section:
    """The interactive 3D view: the fused cloud (RGB, temperature, τ, cluster, classification,
    residual colourings, as the cloud has them) and the splat centres; for a flight fused only in
    tiles, the seeded sample its labelled (else fused) tiles keep (``TILED_SAMPLES``)."""
    labelled = sorted(products.glob("clusters_*/labelled.laz"))
    cloud = _read_cloud(products / "fused_cloud" / "fused_cloud.laz")
    if cloud is None or not len(cloud):
        return tiled_view_section(products, seed)
    index = sample_index(len(cloud), VIEW_POINTS, seed)
    shown = cloud.select(index)
    clusters = None
    chosen = _chosen_clusters(products, labelled)
    if chosen is not None:
        labels = _read_cloud(chosen)
        if len(labels) == len(cloud):
            clusters = (chosen.parent.name.removeprefix("clusters_"), labels.attrs["cluster"][index])
    aligned = [_read_cloud(path) for path in _modality_files(products / "aligned_clouds")]
    return _view(shown, f"{len(shown):,} of {len(cloud):,} fused points", clusters, _residual_of(aligned, shown),
                 _splat_centres(products / "splats" / "splats.ply", cloud.origin, seed))


#: The seeded samples of a tiled fused cloud its products keep (``sample.laz``), the richest first.
TILED_SAMPLES = ("labelled_tiles", "fused_tiles")


def tiled_view_section(products: Path, seed: int = 0) -> Section:
    """The 3D view of a flight fused only in tiles: the sample its labelled or fused tiles keep,
    coloured by the tiled clustering of best silhouette (``tiled_clustering_metrics``) and by the
    registration residuals of the registered clouds' samples (``tiled_integration_metrics``), and the
    splats of that sample that ``tiled_splats`` keeps (``SPLAT_SAMPLE``)."""
    from gaussianfusion_core.splat.tiled import SPLAT_SAMPLE

    found = next((products / name for name in TILED_SAMPLES if (products / name / "sample.laz").is_file()), None)
    if found is None:
        return Section("view", "3D view", note_html("No fused cloud: nothing to draw."))
    sample = _read_cloud(found / "sample.laz")
    total = json.loads((found / "tiles.json").read_text())["points"]
    shown = sample.select(sample_index(len(sample), VIEW_POINTS, seed))
    fields = sorted(name for name in shown.attrs if name.startswith("cluster_"))
    path = products / "tiled_clustering_metrics" / "clustering_metrics.csv"
    scores = pd.read_csv(path) if path.is_file() else None
    if scores is not None and len(scores) and scores["silhouette"].notna().any():
        best = scores.loc[scores["silhouette"].idxmax()]
        fields = [f"cluster_{best['encoder']}_{best['clusterer']}", *fields]
    field = next((name for name in fields if name in shown.attrs), None)
    clusters = (field.removeprefix("cluster_"), shown.attrs[field]) if field else None
    return _view(shown, f"{len(shown):,} of {total:,} fused points (a seeded sample of {found.name})", clusters,
                 _residual_of(list(_tiled_residual_samples(products).values()), shown),
                 splats=_splat_centres(products / "tiled_splats" / SPLAT_SAMPLE, shown.origin, seed))


def _tiled_residual_samples(products: Path) -> dict[str, PointCloud]:
    """Each registered cloud's seeded sample with its residuals that ``tiled_integration_metrics``
    keeps (``tiled_compare.RESIDUAL_SAMPLE``), modality → cloud; none for a flight without it."""
    from gaussianfusion_core.tiled_compare import RESIDUAL_SAMPLE

    prefix, suffix = RESIDUAL_SAMPLE.split("{modality}")
    return {path.name.removeprefix(prefix).removesuffix(suffix): _read_cloud(path)
            for path in sorted((products / "tiled_integration_metrics").glob(RESIDUAL_SAMPLE.format(modality="*")))}


def _view(shown: PointCloud, caption: str, clusters: tuple[str, np.ndarray] | None,
          residual: np.ndarray | None = None, splats: tuple[np.ndarray, np.ndarray] | None = None) -> Section:
    """The 3D view's section of the points ``shown``: their colourings (RGB, temperature, τ,
    ``clusters`` (name, labels), class, ``residual``; height when none) and ``splats``' centres."""
    colourings: dict[str, np.ndarray] = {}
    rgb = rgb_colours(shown)
    if rgb is not None:
        colourings["RGB"] = rgb
    for name, unit, cmap in (("temperature", "°C", "inferno"), ("tau", "τ", "inferno")):
        if name in shown.attrs:
            colours, span = scalar_colours(shown.attrs[name], cmap)
            colourings[f"{name} ({span} {unit})"] = colours
    if clusters is not None:
        colourings[f"cluster ({clusters[0]})"] = categorical_colours(clusters[1])
    if "classification" in shown.attrs:
        colourings["ASPRS class"] = categorical_colours(shown.attrs["classification"])
    if residual is not None:
        colours, span = scalar_colours(residual, "viridis")
        colourings[f"residual ({span} m)"] = colours
    if not colourings:
        colourings["height"] = scalar_colours(shown.xyz[:, 2], "viridis")[0]
    legend = ", ".join(colourings) + (", splats" if splats is not None else "")
    view = point_view_html(shown.xyz, colourings, splats, caption)
    guide = note_html(f"Drag to turn, scroll to zoom; buttons switch the colouring ({legend}). Grey: no value.")
    return Section("view", "3D view", guide + view)


def _chosen_clusters(products: Path, labelled: list[Path]) -> Path | None:
    """The clustering drawn in the 3D view: the best silhouette of the table, else the first."""
    scores = _read_table(products / "clustering_metrics" / "clustering_metrics.parquet")
    if scores is not None and len(scores) and "silhouette" in scores and scores["silhouette"].notna().any():
        best = scores.loc[scores["silhouette"].idxmax()]
        path = products / f"clusters_{best['encoder']}_{best['clusterer']}" / "labelled.laz"
        if path.is_file():
            return path
    return labelled[0] if labelled else None


def _residual_of(registered: list[PointCloud], shown: PointCloud) -> np.ndarray | None:
    """Registration residuals (m) of the shown points, from the nearest point of the ``registered``
    clouds that have them (each aligned modality, or a tiled flight's samples of them); None when
    no modality was registered."""
    from scipy.spatial import cKDTree

    registered = [cloud for cloud in registered if "residual" in cloud.attrs and len(cloud)]
    if not registered:
        return None
    merged = registered[0].concat(registered[1:]) if len(registered) > 1 else registered[0]
    local = merged.absolute_xyz - shown.origin
    distance, nearest = cKDTree(local).query(shown.xyz, k=1, workers=-1)
    values = np.asarray(merged.attrs["residual"], dtype=np.float64)[nearest]
    spacing = np.median(distance) * 10 + 1e-9
    values[distance > spacing] = np.nan  # no registered point near: unknown, not 0
    return values


def _splat_centres(path: Path, origin: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A seeded ``VIEW_SPLATS`` of the splats in ``path`` (a 3DGS PLY): their centres in the frame
    about ``origin`` and their colours (NaN where a splat's colour is unknown); None without them."""
    if not path.is_file():
        return None
    from gaussianfusion_core.splat.ply import read_splats_ply

    from gaussianfusion_core.splat.gaussians import sh_to_rgb

    splats = read_splats_ply(path)
    if not len(splats.centres):
        return None
    index = sample_index(len(splats.centres), VIEW_SPLATS, seed)
    centres = splats.centres[index] + (splats.origin - origin)
    colours = np.clip(np.asarray(sh_to_rgb(splats.sh_dc[index]), dtype=np.float64), 0, 1)
    known = splats.extras.get("colour_known")
    if known is not None:
        colours[np.asarray(known)[index] == 0] = np.nan
    return centres, colours


def links_section(products: Path, link_base: Callable[[Path], str], mlflow_url: str | None) -> Section:
    """A link to every product file of the flight, by asset, and to its MLflow experiment."""
    items = []
    for folder in sorted(path for path in products.iterdir() if path.is_dir() and not path.name.startswith(".")):
        files = sorted(path for path in folder.rglob("*") if path.is_file())
        links = " ".join(f"<a href='{escape(link_base(path))}'>{escape(path.relative_to(folder).as_posix())}</a>"
                         for path in files)
        items.append(f"<li><b>{escape(folder.name)}</b>: {links or 'no files'}</li>")
    mlflow = (f"<p>MLflow experiment of this flight: <a href='{escape(mlflow_url)}'>{escape(mlflow_url)}</a> "
              "(start it with <code>make mlflow</code>).</p>" if mlflow_url else "")
    return Section("products", "Products", mlflow + f"<ul class='links'>{''.join(items)}</ul>")


def flight_page(flight_id: str, title: str, products: Path, *, stage_costs: pd.DataFrame | None = None,
                mlflow_url: str | None = None, link_base: Callable[[Path], str] | None = None,
                progress: Callable[[str], None] | None = None) -> FlightPage:
    """Read a flight's products folder into its page. ``link_base(path)`` gives the href of a
    product file (default: relative to ``products``'s parent's ``report`` folder); ``progress``
    is told each section as it starts."""
    products = Path(products)
    if not products.is_dir():
        raise InputError(products, "no products for this flight (run `gaussianfusion materialize` first)")
    link_base = link_base or (lambda path: "../" + path.relative_to(products).as_posix())
    builders = [("inputs", lambda: inputs_section(products)),
                ("registration", lambda: registration_section(products)),
                ("integration", lambda: integration_section(products)),
                ("change", lambda: change_section(products)),
                ("clustering", lambda: clustering_section(products)),
                ("projections", lambda: projections_section(products)),
                ("renders", lambda: renders_section(products)),
                ("tiles", lambda: tiled_section(products)),
                ("costs", lambda: costs_section(stage_costs)),
                ("view", lambda: view_section(products)),
                ("products", lambda: links_section(products, link_base, mlflow_url))]
    sections = []
    for name, build in builders:
        if progress:
            progress(name)
        sections.append(build())
    return FlightPage(flight_id, title, tuple(sections), page_summary(flight_id, title, products).summary)


def page_summary(flight_id: str, title: str, products: Path) -> FlightPage:
    """A page with no sections, only the summary the index shows: modalities and fused points."""
    summary = {"modalities": ", ".join(path.stem for path in _modality_files(products / "sensor_clouds")) or "—"}
    fused, tiled = products / "fused_cloud" / "fused_cloud.laz", products / "fused_tiles" / "tiles.json"
    if fused.is_file():
        import laspy

        with laspy.open(fused) as reader:
            summary["fused points"] = f"{reader.header.point_count:,}"
    elif tiled.is_file():
        summary["fused points"] = f"{json.loads(tiled.read_text())['points']:,} (in tiles)"
    return FlightPage(flight_id, title, (), summary)


STYLE = """
body{font:14px/1.45 system-ui,-apple-system,Segoe UI,sans-serif;margin:0;color:#1d232a;background:#fafbfc}
header{background:#1f3b57;color:#fff;padding:14px 24px}header h1{margin:0;font-size:21px}
header p{margin:4px 0 0;opacity:.85}nav{position:sticky;top:0;background:#e9eef3;padding:6px 24px;z-index:2}
nav a{margin-right:14px;color:#1f3b57;text-decoration:none;font-weight:600}main{padding:4px 24px 40px}
section{margin:18px 0;border-top:1px solid #d5dde5}h2{font-size:17px;margin:14px 0 8px}
.table{overflow-x:auto}table{border-collapse:collapse;margin:6px 0 12px;font-size:12.5px}
caption{text-align:left;font-weight:600;padding:4px 0}th,td{border:1px solid #d5dde5;padding:3px 7px;text-align:right;white-space:nowrap}
th{background:#eef2f6}td:first-child,th:first-child{text-align:left}figure{display:inline-block;margin:6px 10px 6px 0;vertical-align:top}
figure img{max-width:100%;border:1px solid #d5dde5;background:#fff}figcaption{font-size:12px;color:#4b5866}
.gallery figure img{max-height:360px}.note{color:#4b5866;font-style:italic}ul.links{font-size:12.5px}
ul.links a{margin-right:8px}details summary{cursor:pointer;font-weight:600;margin:6px 0}
"""


def page_html(page: FlightPage, generated: str, index_href: str | None = "index.html") -> str:
    """The page as one HTML document (every figure and the viewer's library inside it), with a
    link back to the index of flights at ``index_href`` when given."""
    nav = "".join(f"<a href='#{section.anchor}'>{escape(section.title)}</a>" for section in page.sections)
    if index_href:
        nav += f"<a href='{escape(index_href)}'>all flights</a>"
    body = "".join(f"<section id='{section.anchor}'><h2>{escape(section.title)}</h2>{section.body}</section>"
                   for section in page.sections)
    facts = " · ".join(f"{escape(key)}: {escape(value)}" for key, value in page.summary.items())
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>{escape(page.title)} — GaussianFusion report</title><style>{STYLE}</style></head><body>"
            f"<header><h1>{escape(page.title)}</h1><p>flight {escape(page.flight_id)} · {facts} · {escape(generated)}</p>"
            f"</header><nav>{nav}</nav><main>{body}</main></body></html>")


def index_html(pages: Sequence[tuple[FlightPage, str]], generated: str) -> str:
    """The index of flights: one row per page (``(page, href)``) with its summary."""
    keys = sorted({key for page, _ in pages for key in page.summary})
    rows = "".join(f"<tr><td><a href='{escape(href)}'>{escape(page.title)}</a></td><td>{escape(page.flight_id)}</td>"
                   + "".join(f"<td>{escape(page.summary.get(key, '—'))}</td>" for key in keys) + "</tr>"
                   for page, href in pages)
    head = "".join(f"<th>{escape(key)}</th>" for key in ["flight", "id", *keys])
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>GaussianFusion flights</title>"
            f"<style>{STYLE}</style></head><body><header><h1>GaussianFusion flights</h1><p>{escape(generated)}</p></header>"
            f"<main><section id='flights'><h2>Flights</h2><table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody>"
            "</table></section></main></body></html>")
