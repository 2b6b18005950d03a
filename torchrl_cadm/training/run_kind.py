"""The interface of a kind of run (model-based, PPO): what the run harness asks of it.

The model-based kind is :data:`torchrl_cadm.training.harness.MODEL_BASED`, the PPO kind
:data:`torchrl_cadm.modelfree.ppo.PPO`.
"""

from __future__ import annotations

from collections.abc import Mapping


class RunKind:
    """What differs between kinds of run (model-based, PPO): how a config is resolved and described.

    Attributes:
        resumable: the dotted config keys a resumed run may change (everything else comes from its saved config).
    """

    resumable: tuple[str, ...] = ()
    #: the resumable key that sets the run's length, and the ``results.json`` entry saying how far it got
    length_key: str = ""

    def done(self, results: Mapping) -> int:
        """How far a run got, in the unit of :attr:`length_key`, from its ``results.json``."""
        raise NotImplementedError

    def resolve(self, cfg: Mapping) -> dict:
        """The resolved, validated config."""
        raise NotImplementedError

    def departures(self, cfg: Mapping) -> list[str]:
        """The values of a resolved config that are not the paper's."""
        raise NotImplementedError

    def owns(self, saved: Mapping) -> bool:
        """Whether a saved config is one of this kind's."""
        raise NotImplementedError

    def identity(self, cfg: Mapping) -> dict:
        """``{"method", "method_label", "task", "seed", "preset"}`` of a resolved config (run-dir name, results)."""
        raise NotImplementedError

    def fixed_fields(self, cfg: Mapping) -> dict:
        """Entries of ``results.json`` after ``protocol_departures`` that only depend on the config."""
        return {}

    def heading(self, ident: Mapping) -> str:
        """How the run is named in the printed protocol note."""
        return f"{ident['method']} on {ident['task']}, preset={ident['preset']}"

    def curve_title(self, cfg: Mapping, ident: Mapping) -> str:
        return f"{ident['method_label']} on {ident['task']} (preset={ident['preset']})"

    def curve_xlabel(self, cfg: Mapping) -> str:
        return "iteration"

    def summary_title(self, results: Mapping) -> str:
        return (f"{results['method_label']} on {results['task']} (preset={results['preset']}, "
                f"{len(results['iterations'])} iterations, {results['metadata']['wall_time_s']:.0f} s)")

    def resumed_note(self, iteration: int, extra: Mapping) -> str:
        return f"resumed after iteration {iteration}"
