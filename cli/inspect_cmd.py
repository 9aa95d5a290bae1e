"""``dwmp inspect episode``: one episode (and, with a checkpoint, a world model's imagination) in Rerun."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from cli.common import console, friendly, out
from dwmp_data.errors import UsageError
from dwmp_data.locks import writable_file

app = typer.Typer(help="Look at episodes and world models in the Rerun viewer.", no_args_is_help=True)


@app.command("episode")
@friendly
def episode_command(
    dataset: Path = typer.Option(..., help="LeRobot dataset directory written by `dwmp collect` (ROOT/REPO_ID)."),
    episode: int = typer.Option(..., min=0, help="Index of the episode to inspect (`dwmp dataset info` lists them)."),
    checkpoint: Path = typer.Option(
        None,
        help="World-model run directory (or .pt) from `dwmp pretrain`: adds its posterior "
        "reconstruction, open-loop and rolling imagination, and their errors.",
    ),
    context: int = typer.Option(8, min=1, help="With --checkpoint: frames observed before the open-loop imagination starts."),
    horizon: int = typer.Option(
        32,
        min=1,
        help="With --checkpoint: steps imagined open-loop; the rolling view shows at each "
        "frame the prediction made this many steps earlier.",
    ),
    save: Path = typer.Option(
        None,
        help="Write the recording to this .rrd file (headless; open it with `rerun FILE`). "
        "The default when neither --spawn nor --serve is given: out/inspect/<name>_episode<N>.rrd.",
    ),
    spawn: bool = typer.Option(False, "--spawn", help="Open the Rerun desktop viewer and stream the recording into it."),
    serve: bool = typer.Option(
        False,
        "--serve",
        help="Serve the Rerun web viewer (on localhost unless --bind says otherwise), print its address and keep "
        "serving until Ctrl-C. The recording is written completely first; Rerun's analytics are off for the "
        "viewers dwmp starts.",
    ),
    bind: str = typer.Option(
        "127.0.0.1",
        help="--serve: address the web page and the gRPC stream listen on. The default serves this machine only; "
        "0.0.0.0 lets anyone on the network read the recording (a warning says so).",
    ),
    web_port: int = typer.Option(9090, min=1, max=65535, help="--serve: port of the web viewer page."),
    grpc_port: int = typer.Option(9876, min=1, max=65535, help="--serve / --spawn: port of the Rerun gRPC stream."),
) -> None:
    """Show one episode in Rerun: depth, proprioception, actions, rewards, the 3D scene, metadata.

    With --checkpoint, also what a world model believes of it: depth truth, reconstruction,
    open-loop and rolling imagination and their errors side by side; predicted vs actual
    proprioception; the imagination error against the horizon.
    """
    from dwmp_data.rerun_episode import Sink
    from dwmp_models.inspect import inspect_episode

    if (save is not None and (spawn or serve)) or (spawn and serve):
        raise UsageError("choose one of --save FILE, --spawn or --serve")
    mode = "spawn" if spawn else "serve" if serve else "save"
    if mode == "save" and save is None:
        save = Path("out/inspect") / f"{dataset.name}_episode{episode}.rrd"
    if mode == "save":
        writable_file(save, "the recording")  # before reading the dataset and running the model
    sink = Sink(mode, save, web_port=web_port, grpc_port=grpc_port, bind=bind)
    if mode == "serve" and sink.public:
        console.print(f"[yellow]warning:[/] serving on {bind}: anyone who can reach this machine can read the recording")
    t0 = time.perf_counter()
    res = inspect_episode(dataset, episode, sink, checkpoint, context, horizon, log=console.print)
    dt = time.perf_counter() - t0
    s = res.summary
    if s.get("depth_mse_k"):
        k = s["horizon"]
        out.print(
            f"{s['model']} @ step {s['step']}: open-loop depth MSE {s['depth_mse_k'][0]:.5f} at k=1, "
            f"{s['depth_mse_k'][-1]:.5f} at k={k} (copy last frame {s['copy_last_mse_k'][-1]:.5f}); "
            f"proprio MSE {s['prop_mse_k'][-1]:.4f} at k={k}",
            soft_wrap=True,
        )
    elif s.get("model"):
        out.print(f"{s['model']} has no temporal prior: the recording shows its reconstruction only")
    if mode == "save":
        size = Path(res.location).stat().st_size / 2**20
        out.print(f"wrote {res.location} ({size:.1f} MB) in {dt:.1f} s; open it with: rerun {res.location}", soft_wrap=True)
        return
    if mode == "spawn":
        out.print(f"streamed to the Rerun viewer ({res.location}) in {dt:.1f} s")
        return
    out.print(f"serving the Rerun web viewer at {res.location}  (Ctrl-C to stop)", soft_wrap=True)
    try:
        while res.sink.server.poll() is None:
            time.sleep(0.5)
        raise UsageError(f"the Rerun server stopped (exit code {res.sink.server.returncode})")
    except KeyboardInterrupt:
        console.print("stopped serving")
    finally:
        res.close()
