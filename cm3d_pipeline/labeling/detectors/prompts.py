"""Open-vocabulary prompts: the synonym table (a data file) and the text each backend is sent."""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from cm3d_pipeline.classes import check_class
from cm3d_pipeline.errors import Cm3dError

DEFAULT_SYNONYMS = "prompt_synonyms.json"


@dataclass(frozen=True)
class PromptTable:
    """Prompt phrases and the class each maps back to.

    Attributes:
        phrases: every phrase in table order (lower case, unique).
        class_of: phrase -> one of the 10 classes.
    """

    phrases: tuple[str, ...]
    class_of: dict[str, str]

    @property
    def classes(self) -> tuple[str, ...]:
        """The classes that have at least one phrase, in table order."""
        return tuple(dict.fromkeys(self.class_of[p] for p in self.phrases))

    def grounding_dino_text(self) -> str:
        """GroundingDINO's prompt form: phrases joined as "a . b . c ." (lower case)."""
        return " . ".join(self.phrases) + " ."


def prompt_table_from_dict(table: dict[str, list[str]], *, where: str = "prompt table") -> PromptTable:
    """Build a PromptTable from {class: [phrase, ...]}; keys starting with "_" are comments.

    Raises:
        Cm3dError: an unknown class, an empty or repeated phrase.
    """
    phrases: list[str] = []
    class_of: dict[str, str] = {}
    for cls, synonyms in table.items():
        if cls.startswith("_"):
            continue
        check_class(cls, where=where)
        if not isinstance(synonyms, list) or not synonyms:
            raise Cm3dError(f"{where}: class {cls} needs a non-empty list of phrases")
        for phrase in synonyms:
            p = str(phrase).strip().lower()
            if not p or p in class_of:
                raise Cm3dError(f"{where}: phrase {phrase!r} of class {cls} is empty or repeated")
            phrases.append(p)
            class_of[p] = cls
    if not phrases:
        raise Cm3dError(f"{where}: no phrases")
    return PromptTable(tuple(phrases), class_of)


def load_prompt_table(path: str | Path | None = None) -> PromptTable:
    """Read the synonym table (default: cm3d_pipeline/data/prompt_synonyms.json).

    Raises:
        Cm3dError: the file is missing, not JSON, or violates `prompt_table_from_dict`.
    """
    if path:
        p = Path(path)
        if not p.is_file():
            raise Cm3dError(f"prompt synonym table {p} does not exist")
        text, where = p.read_text(), str(p)
    else:
        text = resources.files("cm3d_pipeline").joinpath("data", DEFAULT_SYNONYMS).read_text(encoding="utf-8")
        where = f"cm3d_pipeline/data/{DEFAULT_SYNONYMS}"
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise Cm3dError(f"{where}: not valid JSON ({exc})") from exc
    return prompt_table_from_dict(data, where=where)


def class_name_prompts() -> PromptTable:
    """One phrase per class, its name ("traffic_cone" -> "traffic cone"): the no-synonym ablation baseline."""
    from cm3d_pipeline.classes import CLASSES

    return prompt_table_from_dict({c: [c.replace("_", " ")] for c in CLASSES}, where="class-name prompts")
