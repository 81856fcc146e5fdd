"""Candidate models of an adaptive controller and the policy that picks one (no rclpy).

A fit from a few seconds of closed-loop data is 1-4 % off, and the acrobot's swing-up fails on
a 1.5 % gravity error, so one identification gives several candidates (its gravity terms times
``AdaptationConfig.gravity_factors``, each with its own reference).  Every swing-up is credited
to the candidate in use; after ``switch_after_failures`` lost swing-ups in a row the best other
candidate by its Laplace success estimate takes over.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dp_model import BaseParams


@dataclass
class Candidate:
    """One (model, reference, NMPC settings) the controller can swing up with, and its record.

    ``tries`` / ``successes``: swing-ups started with it / that reached the upright hold;
    ``streak``: lost swing-ups in a row since it was last chosen or last succeeded.
    """

    label: str
    params: BaseParams
    X: np.ndarray
    U: np.ndarray
    overrides: dict[str, float] = field(default_factory=dict)
    rti: Any = None                 # its RtiController, built when first used
    tries: int = 0
    successes: int = 0
    streak: int = 0

    @property
    def score(self) -> float:
        """Laplace estimate of its swing-up success rate, (successes + 1) / (tries + 2)."""
        return (self.successes + 1) / (self.tries + 2)

    def credit(self, upright: bool) -> None:
        """A swing-up with it ended: reached the hold (``upright``) or was lost."""
        self.tries += 1
        if upright:
            self.successes += 1
            self.streak = 0
        else:
            self.streak += 1

    def record(self) -> dict[str, Any]:
        return {"label": self.label, "tries": self.tries, "successes": self.successes}


def next_candidate(candidates: list[Candidate], current: int) -> tuple[int, bool]:
    """(index of the best other candidate, whether to identify again): the best by score, the
    newest among equals; identify again when no other has succeeded more often than failed."""
    others = [i for i in range(len(candidates)) if i != current]
    identify_again = not any(candidates[i].successes and candidates[i].score >= 0.5 for i in others)
    return max(others, key=lambda i: (candidates[i].score, i)), identify_again


__all__ = ["Candidate", "next_candidate"]
