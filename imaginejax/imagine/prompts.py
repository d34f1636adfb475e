"""Text-to-image prompts for sub-instructions.

The paper prompts SDXL with the sub-instruction text plus guidance words: positive "indoor, house,
realistic, real estate" and negative "outdoor, text, humans, man, woman, boy, girl, collage"
(EVAL_SPEC section 5.1; the exact wording is not public, so both are configurable).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from imaginejax.errors import ConfigError

DEFAULT_POSITIVE = "indoor, house, realistic, real estate"
DEFAULT_NEGATIVE = "outdoor, text, humans, man, woman, boy, girl, collage"
DEFAULT_TEMPLATE = "{text}, {positive}"


@dataclass(frozen=True)
class PromptConfig:
    positive: str = DEFAULT_POSITIVE
    negative: str = DEFAULT_NEGATIVE
    # How the sub-instruction and the positive words are joined; must contain {text}.
    template: str = DEFAULT_TEMPLATE

    def __post_init__(self):
        if "{text}" not in self.template:
            raise ConfigError(f"prompt template {self.template!r} has no '{{text}}' placeholder")
        try:
            self.template.format(text="x", positive="y")
        except (KeyError, IndexError, ValueError) as exc:
            raise ConfigError(f"prompt template {self.template!r} is not a valid format string "
                              f"(only {{text}} and {{positive}} are known): {exc}") from exc

    def to_json(self) -> dict:
        return asdict(self)


def make_prompt(text: str, config: PromptConfig = PromptConfig()) -> tuple[str, str]:
    """(prompt, negative prompt) for one sub-instruction."""
    text = " ".join(text.split())
    if not text:
        raise ConfigError("cannot build a prompt from an empty sub-instruction")
    prompt = config.template.format(text=text, positive=config.positive)
    # An empty positive part would leave a dangling ", ".
    prompt = prompt.strip().rstrip(",").strip()
    return prompt, config.negative
