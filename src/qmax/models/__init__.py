"""The rollout models, hashed into the run identity: the environment's true equations
(``equations``) and the ensemble learned from the data (``learned``), each a
:class:`qmax.method.rollout.RolloutModel`; :mod:`qmax.models.builders` is the table from the
config's ``dynamics.name`` to their builders."""

from qmax.models.equations import EquationsModel

__all__ = ["EquationsModel"]
