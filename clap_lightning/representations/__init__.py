"""Output representations: what the assistant writes for an action chunk (chosen in YAML by class_path)."""

from clap_lightning.representations.base import Completion, ParsedChunk, Representation, TokenIds
from clap_lightning.representations.clap import ClapRepresentation
from clap_lightning.representations.clap_suffix import ClapSuffixRepresentation
from clap_lightning.representations.grammar import ActionGrammar
from clap_lightning.representations.vla0 import Vla0Representation

__all__ = [
    "ActionGrammar",
    "ClapRepresentation",
    "ClapSuffixRepresentation",
    "Completion",
    "ParsedChunk",
    "Representation",
    "TokenIds",
    "Vla0Representation",
]
