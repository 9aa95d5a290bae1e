"""``dwmp inspect episode``: one episode and what a world model believes of it, in one Rerun recording.

Without a checkpoint the recording is the raw episode of :mod:`dwmp_data.rerun_episode`. With
one, :func:`dwmp_models.imagination.imagine_episode` runs the model over the whole episode and
these entities are added (depth as uint16 millimetres like the stored frames, proprioception in
the wire format's units):

| entity                                  | content                                                    |
|-----------------------------------------|------------------------------------------------------------|
| ``depth/reconstruction``                | the posterior decoded at every frame                       |
| ``depth/openloop``                      | open-loop imagination: posterior over frames [0, context), |
|                                         | then the prior alone; frames context .. context+horizon-1  |
| ``depth/rolling``                       | at frame t, the prediction made ``horizon`` steps earlier  |
|                                         | (from frame context + horizon - 1 on)                      |
| ``depth/error/{reconstruction,openloop,rolling}`` | abs(prediction - truth), mm (0 .. 1 m shown)     |
| ``prediction/rolling/<block>[/<group>]``  | proprioception predicted ``horizon`` steps ahead (for dwmp |
|                                         | psi(K^k phi(o_{t-k})), the Koopman k-step prediction)      |
| ``prediction/openloop/<block>[/<group>]`` | proprioception of the open-loop rollout                  |
| ``prediction/error/joint_pos``          | mean abs error of the rolling joint positions per joint group (rad) |
| ``prediction/error/{depth_mse,prop_mse}/<mode>`` | per-frame MSE of each mode (depth per pixel in units of |
|                                         | the far clip; proprioception normalised, as ``dwmp eval-wm``) |
| ``imagination_error/depth``             | error vs horizon k = 1..horizon (static image of a plot):  |
|                                         | depth MSE of the model beside copying the last observed    |
|                                         | frame                                                      |
| ``imagination_error/proprio``           | the same for the proprioception MSE                        |
| ``model/metadata``                      | checkpoint, model, what each panel shows, the numbers of   |
|                                         | the error-vs-horizon plots (markdown)                      |

Error vs horizon is a static image of a matplotlib plot rather than scalars on a second
``horizon`` timeline or a bar chart: Rerun plots against the one active timeline, so such a plot
would stay empty while the user scrubs frames, and its bar charts name their series by entity
path. Imagination entities start after the context; the open-loop ones hold their last frame
after the window (the panel's title names the window), so that the viewer, which opens at the
last frame, shows every panel (:func:`panels_markdown` says so in the recording).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from dwmp_data import rerun_episode as rre
from dwmp_data.episodes import EpisodeData, depth_to_mm
from dwmp_data.lerobot_io import check_features, depth_shape_of, read_info
from dwmp_data.sampler import read_dataset_episode
from dwmp_data.spec import DEPTH_FAR, JOINT_GROUPS, JOINT_INDEX, STATE, TARGET, wire_signature
from dwmp_models.horizon_plot import PlotWorker, plot_vs_k

RECON, OPENLOOP, ROLLING = "depth/reconstruction", "depth/openloop", "depth/rolling"
ERROR = "depth/error"
PRED = "prediction"
HORIZON, MODEL_META = "imagination_error", "model/metadata"
HORIZON_DEPTH, HORIZON_PROP = f"{HORIZON}/depth", f"{HORIZON}/proprio"
MODES = ("reconstruction", "openloop", "rolling")
ERROR_RANGE_MM = (0.0, 1000.0)
MODE_COLORS = np.array([[127, 127, 127], [31, 119, 180], [214, 39, 40]], np.uint8)


@dataclass
class InspectResult:
    location: str  # .rrd path or viewer address
    recording: rr.RecordingStream  # keep alive while a viewer reads it
    summary: dict
    sink: rre.Recording | None = None  # where it went; ``close()`` stops a served viewer

    def close(self) -> None:
        if self.sink is not None:
            self.sink.close()


def check_wire(dataset: Path, checkpoint: Path, ck: dict) -> None:
    """The checkpoint and the dataset must share the wire format (slot names and depth size)."""
    from dwmp_models.checkpoint import CheckpointError

    check_features(dataset)  # the dataset holds this dwmp's wire format, at its own depth size
    shape = depth_shape_of(read_info(dataset))
    ds_wire = wire_signature(shape)
    if ck.get("wire") != ds_wire:
        raise CheckpointError(
            f"{checkpoint} was trained on wire format {ck.get('wire')} (depth {tuple(ck['model_config']['depth_shape'])}), "
            f"but {dataset} is {ds_wire} (depth {shape}); use a checkpoint trained on this format, "
            "or inspect without --checkpoint"
        )


def inspect_episode(
    dataset: Path | str,
    episode: int,
    sink: rre.Sink,
    checkpoint: Path | str | None = None,
    context: int = 8,
    horizon: int = 32,
    log=None,
) -> InspectResult:
    """Write the inspection of ``episode`` to ``sink``. Every check (episode index, features,
    wire format, span) runs before the sink opens, so a refused inspection writes nothing."""
    dataset = Path(dataset)
    title = f"{dataset} episode {episode}"
    if checkpoint is None:
        rec = rre.inspect_episode(dataset, episode, sink, log=log)
        return InspectResult(rec.location, rec.stream, {"model": None}, rec)
    plots = PlotWorker()  # matplotlib warms up on the other core meanwhile
    try:
        return _inspect_with_model(dataset, episode, sink, Path(checkpoint), context, horizon, title, plots, log)
    finally:
        plots.close()


def _inspect_with_model(dataset, episode, sink, checkpoint, context, horizon, title, plots, log) -> InspectResult:
    from dwmp_models.checkpoint import load_world_model
    from dwmp_models.imagination import check_span, episode_batch, imagine_episode

    model, norm, ck = load_world_model(checkpoint)
    check_wire(dataset, Path(checkpoint), ck)
    ep = read_dataset_episode(dataset, episode, log=log)
    check_span(len(ep), context, horizon)
    im = imagine_episode(model, episode_batch(ep, norm), context, horizon)
    summary = _summary(im, ck, checkpoint)
    bp = model_blueprint(ep, im)

    def fill(rec: rr.RecordingStream) -> None:
        rre.log_episode(rec, ep, title)
        log_imagination(rec, ep, im, norm, plots)
        rec.log(MODEL_META, rr.TextDocument(model_markdown(summary, im), media_type=rr.MediaType.MARKDOWN), static=True)

    rec = rre.record(sink, bp, f"{title} + {ck['model_config']['kind']}", fill)
    return InspectResult(rec.location, rec.stream, summary, rec)


# ---------------------------------------------------------------- logging
def _mm(unit: np.ndarray) -> np.ndarray:
    """Depth in [0, 1] of the far clip (the decoders' range) -> uint16 millimetres."""
    return depth_to_mm(np.clip(unit, 0.0, 1.0) * DEPTH_FAR)


def _abs_error_mm(pred_mm: np.ndarray, truth_mm: np.ndarray) -> np.ndarray:
    return np.abs(pred_mm.astype(np.int32) - truth_mm.astype(np.int32)).astype(np.uint16)


def log_imagination(rec: rr.RecordingStream, ep: EpisodeData, im, norm, plots: PlotWorker | None = None) -> None:
    from dwmp_models.batch import depth_unit  # (torch: imported only when a model is inspected)

    T = len(ep)
    frames = np.arange(T)
    truth_unit = depth_unit(ep.depth_mm)
    truth_prop = norm.prop(ep.state, ep.target)  # o^prop = [state, target], normalised (batch.PROP_NAMES)
    modes = [("reconstruction", RECON, frames, im.recon_depth, im.recon_prop)]
    if im.can_imagine:
        modes += [
            ("openloop", OPENLOOP, im.openloop_frames, im.openloop_depth, im.openloop_prop),
            ("rolling", ROLLING, im.rolling_frames, im.rolling_depth, im.rolling_prop),
        ]
    for i, (mode, path, fr, depth, prop) in enumerate(modes):
        pred_mm = _mm(depth)
        rre.send_depth(rec, path, pred_mm, fr)
        rre.send_depth(rec, f"{ERROR}/{mode}", _abs_error_mm(pred_mm, ep.depth_mm[fr]), fr, ERROR_RANGE_MM, "magma")
        color = MODE_COLORS[i : i + 1]
        rre.send_series(
            rec, f"{PRED}/error/depth_mse/{mode}", ((depth - truth_unit[fr]) ** 2).mean((1, 2)), [mode], fr, colors=color
        )
        if prop is not None:
            rre.send_series(
                rec, f"{PRED}/error/prop_mse/{mode}", ((prop - truth_prop[fr]) ** 2).mean(1), [mode], fr, colors=color
            )
        if mode != "reconstruction":
            state, target = _split_prop(norm.prop_to_raw(prop))
            k = f" ({mode}, k={im.horizon})" if mode == "rolling" else f" (open-loop from {im.context})"
            rre.send_layout(rec, f"{PRED}/{mode}", STATE, state, fr, suffix=k, prediction=mode)
            rre.send_layout(rec, f"{PRED}/{mode}", TARGET, target, fr, suffix=k, prediction=mode)
    if not im.can_imagine:
        return
    # The open-loop views hold their last frame after the window (their title names the window), so
    # that from the first rolling prediction on every depth panel has a picture.
    fr = im.rolling_frames
    err = np.abs(STATE.get(ep.state[fr], "joint_pos") - STATE.get(_split_prop(norm.prop_to_raw(im.rolling_prop))[0], "joint_pos"))
    rre.send_series(
        rec,
        f"{PRED}/error/joint_pos",
        np.stack([err[:, _group_cols(g)].mean(1) for g in JOINT_GROUPS], 1),
        [f"{g} |q error| (k={im.horizon})" for g in JOINT_GROUPS],
        fr,
    )
    log_horizon_error(rec, im, plots)


def _split_prop(prop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """o^prop (..., P) -> (observation.state, observation.target) parts (batch.PROP_NAMES order)."""
    assert prop.shape[-1] == STATE.size + TARGET.size, prop.shape
    return prop[..., : STATE.size], prop[..., STATE.size :]


def _group_cols(group: str) -> list[int]:
    return [JOINT_INDEX[n] for n in JOINT_GROUPS[group]]


def log_horizon_error(rec: rr.RecordingStream, im, plots: PlotWorker | None = None) -> None:
    """Error vs horizon k as static plots (images drawn once by matplotlib): Rerun plots against
    the active timeline only, and its bar charts name their series by entity path."""
    depth = [("model", im.depth_mse_k, MODE_COLORS[2]), ("copy last frame", im.copy_last_mse_k, MODE_COLORS[0])]
    prop = [("model", im.prop_mse_k, MODE_COLORS[1])]
    specs = [(depth, "depth MSE (far clip = 1)"), (prop, "proprio MSE (normalised)")]
    images = plots.draw(specs) if plots is not None else [plot_vs_k(c, y) for c, y in specs]
    rec.log(HORIZON_DEPTH, rr.Image(images[0]), static=True)
    rec.log(HORIZON_PROP, rr.Image(images[1]), static=True)


def _summary(im, ck: dict, checkpoint) -> dict:
    out = {
        "checkpoint": str(checkpoint),
        "model": ck["model_config"]["kind"],
        "step": ck.get("step"),
        "trained_on": ck.get("dataset", {}).get("path"),
        "context": im.context,
        "horizon": im.horizon,
        "recon_depth_mse": None,
    }
    if im.can_imagine:
        out.update(
            error_starts=len(im.error_starts),
            depth_mse_k=im.depth_mse_k.tolist(),
            copy_last_mse_k=im.copy_last_mse_k.tolist(),
            prop_mse_k=im.prop_mse_k.tolist(),
        )
    return out


def model_markdown(summary: dict, im) -> str:
    lines = [
        f"# {summary['model']} world model",
        "",
        "| field | value |",
        "|---|---|",
        *[f"| {k} | {summary[k]} |" for k in ("checkpoint", "model", "step", "trained_on", "context", "horizon")],
    ]
    lines += ["", panels_markdown(im)]
    if not im.can_imagine:
        return "\n".join([*lines, "", "This model has no temporal prior: only the reconstruction is shown."])
    lines += [
        "",
        f"## Imagination error vs horizon ({summary['error_starts']} evenly spaced starts)",
        "",
        "| k | depth MSE | copy last | proprio MSE |",
        "|---|---|---|---|",
    ]
    for k in range(1, im.horizon + 1):
        lines.append(f"| {k} | {im.depth_mse_k[k - 1]:.5f} | {im.copy_last_mse_k[k - 1]:.5f} | {im.prop_mse_k[k - 1]:.4f} |")
    return "\n".join(lines)


# ---------------------------------------------------------------- blueprint
def panel_titles(im) -> dict[str, str]:
    """Depth-grid entity -> its (short) title; :func:`panels_markdown` says what each shows."""
    titles = {rre.DEPTH_TRUTH: "truth", RECON: "posterior", f"{ERROR}/reconstruction": "err posterior"}
    if im.can_imagine:
        c, k = im.context, im.horizon
        titles |= {
            OPENLOOP: f"open-loop {c}-{c + k - 1}",
            ROLLING: f"rolling k={k}",
            HORIZON_DEPTH: "MSE vs k",
            f"{ERROR}/openloop": "err open-loop",
            f"{ERROR}/rolling": "err rolling",
        }
    return titles


def panels_markdown(im) -> str:
    """What each panel shows, in full (the titles are short so that they fit)."""
    lines = [
        "## The panels",
        "",
        "- **truth**: the stored depth frame (held between 10 Hz camera frames).",
        "- **posterior**: the posterior state decoded at every frame (what the model sees now).",
        "- **err posterior / err open-loop / err rolling**: |prediction - truth| in mm, 0 .. 1 m.",
    ]
    if im.can_imagine:
        c, k = im.context, im.horizon
        lines += [
            f"- **open-loop {c}-{c + k - 1}**: the posterior over frames 0..{c - 1}, then the prior alone for "
            f"{k} steps (frames {c}..{c + k - 1}); after frame {c + k - 1} the panel holds that last prediction.",
            f"- **rolling k={k}**: at frame t, the prediction made {k} steps earlier (from frame t-{k}); "
            f"blank before frame {c + k - 1}, the first frame with {c} frames of context behind its start.",
            "- **MSE vs k**: depth error vs horizon over evenly spaced starts, the model beside copying the "
            "last observed frame (numbers below). Per-frame errors: the *model errors* tab.",
            f"- The time panel selects the open-loop window (frames {c}..{c + k - 1}); the viewer opens at "
            "the last frame, where every panel holds a picture.",
        ]
    lines += [
        "",
        "In the plots, **lines are the truth and markers the predictions** (crosses: rolling, circles: "
        "open-loop), in a lighter tint of the truth's colour. A plot with more than "
        f"{rre.LEGEND_MAX_SERIES} series (or one, named by its title) hides its legend: hover a curve for its name.",
    ]
    return "\n".join(lines)


def model_blueprint(ep: EpisodeData, im) -> rrb.Blueprint:
    """The raw layout with the depth views side by side (truth, reconstruction, open-loop,
    rolling; their errors below) and the predictions drawn into the proprioception plots."""
    titles = panel_titles(im)

    def v(path: str) -> rrb.Spatial2DView:
        return rre.depth_view(path, titles[path])

    top = [v(rre.DEPTH_TRUTH), v(RECON)]
    bottom = [rrb.TextDocumentView(origin=f"/{rre.METADATA}", name="metadata"), v(f"{ERROR}/reconstruction")]
    if im.can_imagine:
        top += [v(OPENLOOP), v(ROLLING)]
        bottom[0] = v(HORIZON_DEPTH)
        bottom += [v(f"{ERROR}/openloop"), v(f"{ERROR}/rolling")]
    grid = rrb.Grid(*top, *bottom, grid_columns=len(top))

    def predicted(path: str) -> list[str]:
        rel = path.removeprefix(f"{rre.PROPRIO}/")
        return [f"{PRED}/rolling/{rel}", f"{PRED}/openloop/{rel}"] if im.can_imagine else []

    modes = len(MODES) if im.can_imagine else 1
    errors = [
        rrb.TimeSeriesView(origin=f"/{PRED}/error/depth_mse", name="depth MSE per frame", plot_legend=rre.legend(modes)),
        rrb.TimeSeriesView(
            origin=f"/{PRED}/error/prop_mse", name="proprio MSE per frame (normalised)", plot_legend=rre.legend(modes)
        ),
    ]
    more = {}
    if im.can_imagine:
        groups = len(JOINT_GROUPS)
        more = {
            "joint positions": [
                rrb.TimeSeriesView(origin=f"/{PRED}/error/joint_pos", name="|q error| per group", plot_legend=rre.legend(groups))
            ]
        }
        errors.append(rrb.Spatial2DView(origin=f"/{HORIZON_PROP}", name="proprio MSE vs horizon k"))
    first = [rrb.Vertical(*errors, rrb.TextDocumentView(origin=f"/{MODEL_META}", name="model"), name="model errors")]
    highlight = (im.context, im.context + im.horizon - 1) if im.can_imagine else None
    return rre.episode_blueprint(
        ep, depth_panel=grid, tabs_extra=predicted, tabs_more=more, last_tabs=first, metadata_tab=True, highlight=highlight
    )
