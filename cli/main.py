"""The ``dwmp`` command: one thin module per command, wired here."""

from __future__ import annotations

import typer

from cli.assets_cmd import assets_command
from cli.collect_cmd import collect_command
from cli.common import reflow_help
from cli.dataset_cmd import app as dataset_app
from cli.eval_cmd import eval_command
from cli.inspect_cmd import app as inspect_app
from cli.mcap_cmd import export_mcap_command, import_mcap_command
from cli.pretrain_cmd import eval_wm_command, pretrain_command
from cli.scene_cmd import scene_command
from cli.student_cmd import export_onnx_command, finetune_student_command
from cli.teacher_cmd import train_bar_teacher_command

app = typer.Typer(
    name="dwmp",
    help="DWMP workbench: G1 obstacle traversal in MuJoCo, teacher data, dual world models.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("assets")(assets_command)
app.command("eval")(eval_command)
app.command("collect")(collect_command)
app.command("scene")(scene_command)
app.command("import-mcap")(import_mcap_command)
app.command("export-mcap")(export_mcap_command)
app.command("pretrain")(pretrain_command)
app.command("eval-wm")(eval_wm_command)
app.command("finetune-student")(finetune_student_command)
app.command("export-onnx")(export_onnx_command)
app.command("train-bar-teacher")(train_bar_teacher_command)
app.add_typer(dataset_app, name="dataset")
app.add_typer(inspect_app, name="inspect")
reflow_help(app)


if __name__ == "__main__":
    app()
