"""Models: one Decision Transformer class for the five variants."""

from condt.models.decision_transformer import DecisionTransformer

__all__ = ["DecisionTransformer"]
