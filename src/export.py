"""Export a run's greedy policy as a controller on Gymnasium observations (TorchScript or ONNX).

python src/export.py RUN_ID --out controller.pt                 # the selected iteration
python src/export.py RUN_ID --iteration 42 --out controller.pt  # an explicit one
python src/export.py RUN_ID --out c.pt --tracking-uri http://127.0.0.1:5000
python src/export.py RUN_ID --format onnx --out controller.onnx # for ONNX Runtime (the onnx extra)

The file is a torch.jit.ScriptModule: module(obs) maps a batch of observations (B, obs_dim)
float32 to the greedy actions argmax_a Q(s, a) (B,) int64, ties to the lowest action index; it
needs only torch (torch.jit.load(path)). Its metadata (env, run id, experiment, iteration,
selection rule, run_key, code_version, obs_dim, n_actions, action names) are the extra file
qmax.json (torch.jit.load(path, _extra_files={"qmax.json": ""})) and module attributes
(module.env, module.iteration, ...). Exit status 2 with a message, and no file written, when the
store, the run or the checkpoint is unusable.

With --format onnx the file is an ONNX model: input "observation" (B, obs_dim) float32, outputs
"action" (B,) int64 (the same greedy actions) and "q_values" (B, A) float32; the same metadata
are its metadata property qmax.json. It needs only onnxruntime to run
(examples/run_onnx_controller.py); exporting needs the onnx extra (onnx, onnxscript).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout without installing

from qmax.choices import PROJECT_ROOT  # noqa: E402
from qmax.interop import export  # noqa: E402


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python src/export.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_id", metavar="RUN_ID", help="the MLflow run id of a training run")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--iteration", type=int, default=None, metavar="I",
        help="export the policy of iteration I (its checkpoint checkpoints/q_iter_III.pt)",
    )  # fmt: skip
    which.add_argument(
        "--selected", action="store_true",
        help="export the iteration the analysis selects: the highest --select-by value, ties to "
        "the earliest (the default)",
    )  # fmt: skip
    p.add_argument(
        "--select-by", choices=export.SELECT_BY, default="policy_value",
        help="the offline metric --selected maximises (default: policy_value, the paper's)",
    )  # fmt: skip
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="the file to write")
    p.add_argument(
        "--format", choices=("torchscript", "onnx"), default="torchscript",
        help="torchscript (default: needs torch to run) or onnx (needs onnxruntime to run)",
    )  # fmt: skip
    p.add_argument(
        "--tracking-uri", default=None,
        help="MLflow store to read (never created). Default: $MLFLOW_TRACKING_URI, else "
        f"sqlite:///{PROJECT_ROOT}/mlflow.db",
    )  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from qmax import analysis

    uri = args.tracking_uri or analysis.default_uri(PROJECT_ROOT)
    if args.format == "onnx":
        try:
            import onnx  # noqa: F401
            import onnxscript  # noqa: F401
        except ImportError as err:
            print(
                f"export: error: --format onnx needs the onnx extra ({err.name} is missing): "
                "pip install -e '.[onnx]'",
                file=sys.stderr,
            )
            return 2
    try:
        client = analysis.open_store(uri)
        module = export.from_run(client, args.run_id, args.iteration, args.select_by)
        meta = export.metadata_of(module)
        if args.format == "onnx":
            export.save_onnx(module, args.out, meta)
        else:
            export.save(export.script(module), args.out, meta)
    except (export.ControllerError, analysis.AnalysisError) as err:
        print(f"export: error: {err}", file=sys.stderr)
        return 2
    print(
        f"controller: {args.out.resolve()} (run {meta['run_id']}, env {meta['env']}, iteration "
        f"{meta['iteration']}: {meta['selection']}; observations (B, {meta['obs_dim']}) -> "
        f"actions in 0..{meta['n_actions'] - 1})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
