"""Models: one Decision Transformer class for the five variants.

Importing this package installs the GPT's CPU fast path (`condt.models.fast`, which imports the
plain `condt.models.transformer` and installs itself there), so every GPT built through it runs
fast on CPU."""

from condt.models import fast  # noqa: F401  (installs GPT.forward's CPU path)
from condt.models.decision_transformer import DecisionTransformer

__all__ = ["DecisionTransformer"]
