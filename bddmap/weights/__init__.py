"""The weights bddmap ships: a CPU frontend and a NeMO fusion from the reference run.

``frontend.pt`` (``bddmap.nemo.frontend/1``) and ``fusion.pt`` (``bddmap.nemo.checkpoint/1``)
are ordinary bddmap checkpoints, read weights-only with their digest checked like any
other; ``MODEL_CARD.md`` says what they were trained on, with which options, how they
scored and what they are not good for; ``card.json`` holds the same facts for programs.
``scripts/ship_weights.py DATASET`` writes all four from a finished reference run
(``scripts/make_synth_dataset.py``).

``bddmap benchmark DATASET`` without ``--frontend``, ``--predictions`` and
``--checkpoint`` uses them (and says so in one line).

    >>> from bddmap import weights
    >>> s = weights.shipped()
    >>> s is None or (s.frontend.name, s.fusion.name) == ("frontend.pt", "fusion.pt")
    True
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

__all__ = ["FOLDER", "Shipped", "shipped"]

#: where the shipped files live (inside the installed package)
FOLDER = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Shipped:
    frontend: Path
    fusion: Path
    card: Path  # MODEL_CARD.md
    facts: dict  # card.json

    def describe(self) -> str:
        """One line: what these weights are and where their model card is."""
        f = self.facts
        return (f"the shipped weights ({f.get('trained_on', 'the reference run')}, {f.get('date', 'undated')}; "
                f"model card {self.card})")


def shipped(folder: Path = FOLDER) -> Shipped | None:
    """The shipped weights, or None when this copy of bddmap has none (a checkout before they were made)."""
    paths = [folder / n for n in ("frontend.pt", "fusion.pt", "MODEL_CARD.md", "card.json")]
    if not all(p.is_file() for p in paths):
        return None
    facts = json.loads(paths[3].read_text(encoding="utf-8"))
    return Shipped(paths[0], paths[1], paths[2], facts if isinstance(facts, dict) else {})
