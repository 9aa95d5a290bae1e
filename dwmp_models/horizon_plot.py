"""Error-vs-horizon plots for ``dwmp inspect episode``, drawn by matplotlib in a child process.

matplotlib's import and first figure cost ~0.7 s; a child started before the world model loads does
that on the other core while torch imports and the model imagines, and then draws in ~0.1 s. The
child imports numpy and matplotlib only (this module must stay free of torch). Should it fail, the
plots are drawn in this process: slower, never missing.
"""

from __future__ import annotations

import pickle
import subprocess
import sys

import numpy as np

#: (label, values over k = 1..K, RGB 0-255) per curve, and the y label: one plot.
Plot = tuple[list[tuple[str, np.ndarray, np.ndarray]], str]


def plot_vs_k(curves, ylabel: str) -> np.ndarray:
    """A small line plot vs horizon k as an (H, W, 3) uint8 array."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.0, 2.6), dpi=100)
    ax = fig.add_axes((0.19, 0.2, 0.77, 0.75))  # fixed margins: a constrained layout costs ~0.2 s per plot
    for name, values, color in curves:
        values = np.asarray(values)
        ax.plot(np.arange(1, len(values) + 1), values, marker="o", markersize=3, color=np.asarray(color) / 255.0, label=name)
    ax.set_xlabel("horizon k (steps of 20 ms)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


class PlotWorker:
    """A child process that has matplotlib warm by the time the numbers are known."""

    def __init__(self):
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", "from dwmp_models.horizon_plot import _serve; _serve()"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
        except OSError:
            self.proc = None

    def draw(self, plots: list[Plot]) -> list[np.ndarray]:
        if self.proc is not None:
            try:
                out, _ = self.proc.communicate(pickle.dumps(plots), timeout=60)
                images = pickle.loads(out) if self.proc.returncode == 0 else None
                if isinstance(images, list) and len(images) == len(plots):
                    return images
            except (subprocess.TimeoutExpired, pickle.UnpicklingError, EOFError, OSError):
                self.close()
        return [plot_vs_k(curves, ylabel) for curves, ylabel in plots]

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _serve() -> None:
    plot_vs_k([("warm", np.zeros(2), np.zeros(3))], "warm")  # import and first-figure costs, now
    plots = pickle.loads(sys.stdin.buffer.read())
    sys.stdout.buffer.write(pickle.dumps([plot_vs_k(curves, ylabel) for curves, ylabel in plots]))
