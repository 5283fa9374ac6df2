"""The dataset sources: a table from the config's ``dataset.name`` to what obtains a run's
transitions. Hashed into the run identity, since a source decides numbers (the order of a
collection's arguments, a user file's row limit, the checks that let data in).

A source runs in two steps. ``prepare(request)`` is cheap and comes before the tracking store is
touched: the environment, a user's file read and checked, a controller loaded and called once.
It returns a :class:`Prepared`: the environment, the data's part of the run key, the tags that
say what the data are, and :meth:`Prepared.load`, called once the run is claimed: the
transitions, from the cache or a new collection (a user's data: those already read).

Adding a source (the extending guide's checklist): a function ``(Request) -> Prepared`` here, a
row in :data:`SOURCES`, its name in :data:`qmax.choices.DATASETS` and ``conf/dataset/<name>.yaml``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qmax import choices, envs
from qmax.data import behaviour, user_data
from qmax.data.transitions import Transitions, cache_paths, load_or_collect
from qmax.data.user_data import DatasetError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Request:
    """What a source takes of a run's config (read once, by :meth:`of`)."""

    dataset: Any  # the typed `dataset` config (its source's keys)
    env: str  # the `env` option (``none``: the data define the environment)
    min_rows: int  # the fewest transitions a user's data may hold
    reward_formula: bool  # the rollouts apply the env's reward formula: logged rewards must be it

    @classmethod
    def of(cls, c) -> Request:
        """The request of a typed config ``c``: a user's data needs at least a mini-batch (and 10
        rows); the reward formula is applied under the equations and with ``reward=known``."""
        formula = c.dynamics.name == "equations" or c.dynamics.reward == "known"
        return cls(c.dataset, c.env.name, max(c.fit.batch_size, 10), formula)


@dataclass(frozen=True)
class Prepared:
    """A checked source, before its transitions are loaded."""

    env: envs.Env
    load: Callable[[], Transitions]  # the transitions: the cache, a collection or the user's data
    digest: str = ""  # the data's part of the run key ('' where the config says it all)
    tags: dict[str, str] = field(default_factory=dict)  # what the data are, as run tags
    collected: bool = False  # collected here: the behaviour is measured (:func:`collected_tags`)
    made_by: dict[str, str] = field(default_factory=dict)  # tags of a collection's policy
    user_sha256: str | None = None  # a user's data: the SHA-256 of its arrays
    source: str = ""  # where the data come from (a file, a Minari id, the collection's cache)


def random_policy(req: Request) -> Prepared:
    """``dataset=random_policy``: uniformly random actions on the env's Gymnasium twin (cached)."""
    env, ds = envs.get(req.env), req.dataset
    return Prepared(
        env,
        lambda: load_or_collect(env, ds.cache_dir, ds.size, ds.seed),
        collected=True,
        made_by={"dataset_controller": "random", "dataset_epsilon": "1"},
        source=str(cache_paths(ds.cache_dir, env, ds.size, ds.seed)[0]),
    )


def controller(req: Request) -> Prepared:
    """``dataset=controller`` (and the regimes): a controller's transitions with a share of
    random actions (:mod:`qmax.data.behaviour`, cached); the controller checked by one call."""
    env, ds = envs.get(req.env), req.dataset
    ctrl = behaviour.load(ds.controller, env)
    tags = {
        "dataset_controller": ctrl.spec,
        **({} if ctrl.builtin else {"dataset_controller_sha256": ctrl.ident}),
        "dataset_epsilon": f"{ds.epsilon:g}",
        "dataset_random_part": f"{ds.random_part:g}",
    }

    def load() -> Transitions:
        return behaviour.load_or_collect(
            env, ctrl, ds.cache_dir, ds.size, ds.seed, ds.epsilon, ds.random_part
        )

    meta = behaviour.cache_metadata(env, ctrl, ds.size, ds.seed, ds.epsilon, ds.random_part)
    npz = behaviour.cache_paths(ds.cache_dir, meta, env)[0]
    return Prepared(env, load, behaviour.digest(ctrl), tags, collected=True, source=str(npz))


def _user(req: Request, read: Callable[..., Transitions], where: str, source: str) -> Prepared:
    """A user's checked transitions and their environment: the named one (the data's states must
    be its states, and where the rollouts use its reward formula, the logged rewards must be
    that formula's), or, for ``env=none``, one made from the data (:func:`qmax.envs.from_data`).
    Raises :class:`DatasetError`."""
    named = None if req.env == envs.NONE else envs.get(req.env)
    n_actions = named.n_actions if named is not None else req.dataset.n_actions
    data = read(n_actions=n_actions, min_rows=req.min_rows, limit=req.dataset.size)
    if named is None:
        env = envs.from_data(data.s_t, n_actions or int(data.a_t.max()) + 1)
    else:
        env = named
        _check_against(data, env, where, req.reward_formula)
    sha = user_data.digest(data)
    return Prepared(env, lambda: data, sha, {"dataset_sha256": sha}, user_sha256=sha, source=source)


def _check_against(data: Transitions, env: envs.Env, where: str, reward_formula: bool) -> None:
    if data.s_t.shape[1] != env.state_dim:
        raise DatasetError(
            f"{where}: array s_t has {data.s_t.shape[1]} state variables, env={env.name} has "
            f"{env.state_dim} ({', '.join(env.state_names)}); use env=none for other data"
        )
    if reward_formula:
        formula = env.reward(data.s_t, data.a_t, data.s_tp1)
        gap = float((formula - data.r_t).abs().max())
        if gap > 1e-6 * max(1.0, float(formula.abs().max())):
            raise DatasetError(
                f"{where}: array r_t is not env={env.name}'s reward formula "
                f"({env.reward_definition}; largest difference {gap:.3g}), which the rollouts "
                "would use: use dynamics=learned dynamics.reward=learned, or save that reward"
            )


def file(req: Request) -> Prepared:
    """``dataset=file``: a user's ``.npz`` (:func:`qmax.data.user_data.load_file`)."""
    path = req.dataset.path
    source = str(Path(path).expanduser().resolve())
    return _user(
        req, lambda **kw: user_data.load_file(path, **kw), f"dataset.path={path!r}", source
    )


def minari(req: Request) -> Prepared:
    """``dataset=minari``: a local Minari dataset (:func:`qmax.data.user_data.load_minari`)."""
    ident = req.dataset.id
    return _user(
        req, lambda **kw: user_data.load_minari(ident, **kw), f"dataset.id={ident!r}",
        f"minari:{ident}",
    )  # fmt: skip


SOURCES: dict[str, Callable[[Request], Prepared]] = {
    "random_policy": random_policy,
    "controller": controller,
    "file": file,
    "minari": minari,
}


def check_table() -> None:
    """:data:`SOURCES` names exactly the config's choices (an ImportError otherwise)."""
    if tuple(SOURCES) != choices.DATASETS:
        raise ImportError("qmax.data.sources.SOURCES and qmax.choices.DATASETS disagree")


check_table()


def prepare(req: Request) -> Prepared:
    """The source of ``req.dataset.name``, checked (a row of :data:`SOURCES`)."""
    return SOURCES[req.dataset.name](req)


def collected_tags(prep: Prepared, data: Transitions) -> dict[str, str]:
    """The tags of collected data once loaded: the collecting policy (where the source did not
    tag it) and the behaviour's statistics ``dataset_<statistic>``
    (:func:`qmax.data.behaviour.statistics`), also logged; none for a user's data."""
    if not prep.collected:
        return {}
    stats = behaviour.statistics(data, prep.env)
    log.info(
        "dataset: %d complete episodes, mean length %.1f (min %d, max %d), mean return %.2f, "
        "%d terminal transitions", stats["episodes"], stats["mean_episode_length"],
        stats["min_episode_length"], stats["max_episode_length"], stats["mean_return"],
        stats["terminal_transitions"],
    )  # fmt: skip
    return {**prep.made_by, **{f"dataset_{k}": f"{v:.6g}" for k, v in stats.items()}}


def load(req: Request) -> tuple[Transitions, envs.Env, str | None]:
    """The transitions of ``req`` as a run obtains them, their environment and a user's data's
    SHA-256 (None for collected data): for tools that need the data without a run (the peers)."""
    prep = prepare(req)
    return prep.load(), prep.env, prep.user_sha256
