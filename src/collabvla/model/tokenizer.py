"""Tokenizers: an offline byte-level BPE for small configs, and the special tokens every tokenizer needs.

Nothing is downloaded. For a pretrained backbone the tokenizer comes from its local folder; for a random
backbone (``tiny``) a byte-level BPE is trained in-process on a small corpus of manipulation language. Byte-level
BPE covers any text (unknown words fall back to bytes), so the corpus only shapes which merges exist.
"""

from __future__ import annotations

import functools
import itertools

from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

from collabvla.prompts import SPECIAL_TOKENS

PAD, BOS, EOS = "<pad>", "<s>", "</s>"

_COLOURS = ("red", "green", "blue", "yellow", "orange", "purple", "white", "black", "brown", "pink", "grey")
_OBJECTS = (
    "cube",
    "block",
    "spoon",
    "carrot",
    "eggplant",
    "cloth",
    "plate",
    "basket",
    "drawer",
    "can",
    "bowl",
    "cup",
    "item",
    "object",
    "handle",
    "table",
    "gripper",
    "towel",
    "sponge",
    "bottle",
    "apple",
    "box",
    "lid",
)
_VERBS = (
    "pick up",
    "put",
    "place",
    "move",
    "stack",
    "open",
    "close",
    "grasp",
    "lift",
    "release",
    "push",
    "pull",
    "reach",
    "lower",
    "drop",
    "approach",
    "retrieve",
    "store",
    "sort",
    "clear",
)
_PREPOSITIONS = (
    "on",
    "in",
    "into",
    "onto",
    "near",
    "next to",
    "on top of",
    "inside",
    "left of",
    "right of",
    "behind",
)
_PHRASES = (
    "I see",
    "the target is",
    "which one should I",
    "there are two",
    "I am not sure",
    "the gripper is empty",
    "I dropped the",
    "the previous frame",
    "does not match",
    "the drawer is open",
    "the drawer is closed",
    "next I will",
    "because",
    "first",
    "then",
    "finally",
    "done",
    "the task is complete",
    "I need help",
    "please tell me",
    "should I",
    "or the",
    "the human says",
    "use the",
    "on the left",
    "on the right",
    "what colour",
    "how many",
    "is in the gripper",
    "yes",
    "no",
    "I don't know",
    "subgoal",
    "step",
)


def _corpus() -> list[str]:
    lines = [" ".join(p) for p in itertools.product(_VERBS, ("the",), _COLOURS, _OBJECTS)]
    lines += [
        f"{c} {o} {p} the {c2} {o2}"
        for c, o, p, c2, o2 in zip(
            itertools.cycle(_COLOURS),
            _OBJECTS * 3,
            itertools.cycle(_PREPOSITIONS),
            reversed(_COLOURS * 6),
            _OBJECTS * 3,
        )
    ]
    lines += list(_PHRASES) + [f"{a}, {b}." for a, b in itertools.product(_PHRASES[:12], _PHRASES[12:])]
    lines += [f"step {i} of {j}" for i in range(10) for j in range(10)]
    return lines


@functools.lru_cache(maxsize=4)
def _train_bpe(vocab_size: int) -> str:
    """Train the BPE once per process and size; returns its JSON (deterministic for a given size)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=[PAD, BOS, EOS],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_corpus(), trainer=trainer)
    return tok.to_str()


def build_offline_tokenizer(vocab_size: int) -> PreTrainedTokenizerFast:
    """A byte-level BPE tokenizer trained in-process (no download), *without* our special tokens."""
    from tokenizers import Tokenizer

    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=Tokenizer.from_str(_train_bpe(vocab_size)),
        pad_token=PAD,
        bos_token=BOS,
        eos_token=EOS,
    )
    return tokenizer


def load_tokenizer(path: str) -> PreTrainedTokenizerBase:
    """A tokenizer from a local folder (never the hub)."""
    return AutoTokenizer.from_pretrained(path, local_files_only=True, trust_remote_code=False)


def add_special_tokens(tokenizer: PreTrainedTokenizerBase, extra: tuple[str, ...] | list[str] = ()) -> list[int]:
    """Add ``[NOW] [PAST] [ACT] <HumanTip> </HumanTip>``, the placeholders and ``extra`` (the token head's action
    tokens) where missing.

    Returns the ids of the tokens that were added (contiguous, at the end of the vocabulary); tokens the
    tokenizer already has (e.g. InternVL's ``<img>``, ``<IMG_CONTEXT>``) are reused as they are.
    """
    vocab = tokenizer.get_vocab()
    missing = [t for t in (*SPECIAL_TOKENS, *extra) if t not in vocab]
    if missing:
        tokenizer.add_special_tokens(
            {"additional_special_tokens": missing}, replace_extra_special_tokens=False
        )
    if tokenizer.pad_token is None:
        tokenizer.pad_token = tokenizer.eos_token
    return [tokenizer.convert_tokens_to_ids(t) for t in missing]
