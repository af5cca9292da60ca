"""The token ids a representation needs from the tokenizer (digits, space, ``?``, end of turn, ``</think>``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TokenIds:
    """The token ids a representation needs from a digit-level tokenizer."""

    digits: tuple[int, ...]
    space: int
    question: int
    eos: int
    think_end: int | None

    @classmethod
    def from_tokenizer(cls, tokenizer, eos_token: str) -> TokenIds:
        def single(text: str) -> int:
            ids = tokenizer.encode(text, add_special_tokens=False)
            if len(ids) != 1:
                raise ValueError(
                    f"the tokenizer splits {text!r} into {len(ids)} tokens {ids}; action masking and the action "
                    "grammar need a tokenizer that writes every digit as its own token (Qwen2.5/3/3.5 do)"
                )
            return ids[0]

        digits = tuple(single(str(d)) for d in range(10))
        pair = tokenizer.encode("1 1", add_special_tokens=False)
        if len(pair) != 3 or pair[0] != digits[1] or pair[2] != digits[1]:
            raise ValueError(
                f"the tokenizer does not give the space between integers its own token: '1 1' -> {pair}"
            )
        think_end = tokenizer.convert_tokens_to_ids("</think>")
        unk = getattr(tokenizer, "unk_token_id", None)
        think_end = None if think_end is None or think_end == unk else think_end
        return cls(
            digits=digits,
            space=pair[1],
            question=single("?"),
            eos=single(eos_token),
            think_end=think_end,
        )
