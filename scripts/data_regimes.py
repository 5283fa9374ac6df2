"""Print the behaviour of the data regimes: for each environment and regime, the dataset exactly
as a run composes it (conf/, with the overrides given), collected or read from the cache, and its
statistics (qmax.data.behaviour.statistics): complete episodes, mean / min / max length, mean return
(the data's reward), terminal transitions. A markdown table, the one in docs/own-data.md.

python scripts/data_regimes.py                                   # cartpole, acrobot; 20k, seed 0
python scripts/data_regimes.py --envs cartpole --regimes medium dataset.epsilon=0.4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.core.config_store import ConfigStore  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from qmax import data, envs  # noqa: E402
from qmax.choices import DATA_REGIMES, PROJECT_ROOT  # noqa: E402
from qmax.data import behaviour  # noqa: E402
from qmax.experiment.config import QmaxConfig, typed  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python scripts/data_regimes.py", description=__doc__)
    p.add_argument("--envs", nargs="+", default=["cartpole", "acrobot"])
    p.add_argument("--regimes", nargs="+", default=list(DATA_REGIMES), choices=DATA_REGIMES)
    p.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. dataset.size=5000")
    args = p.parse_args(argv)
    ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(PROJECT_ROOT))
    head = "| env | regime | controller | epsilon | random part | size | episodes | mean length "
    print(head + "| min | max | mean return | terminal transitions |")
    print("|---" * 12 + "|")
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        for name in args.envs:
            for regime in args.regimes:
                overrides = [f"env={name}", f"dataset={regime}", *args.overrides]
                ds = typed(compose(config_name="config", overrides=overrides)).dataset
                env = envs.get(name)
                if ds.name == "random_policy":
                    d = data.load_or_collect(env, ds.cache_dir, ds.size, ds.seed)
                    who, eps, part = "random", 1.0, 0.0
                else:
                    ctrl = behaviour.load(ds.controller, env)
                    d = behaviour.load_or_collect(
                        env, ctrl, ds.cache_dir, ds.size, ds.seed, ds.epsilon, ds.random_part
                    )
                    who, eps, part = ds.controller, ds.epsilon, ds.random_part
                st = behaviour.statistics(d, env)
                print(
                    f"| {name} | {regime} | `{who}` | {eps:g} | {part:g} | {len(d)} | "
                    f"{st['episodes']} | {st['mean_episode_length']:.1f} | "
                    f"{st['min_episode_length']} | {st['max_episode_length']} | "
                    f"{st['mean_return']:.1f} | {st['terminal_transitions']} |",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
