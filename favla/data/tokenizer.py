"""Instruction tokenizers: SentencePiece (Gemma / PaliGemma ``.model``) or a self-contained byte-level one.

``make_tokenizer(path=None)``:

- with a path: ``SentencePieceTokenizer`` — ids as in openpi's PaliGemma prompt format: ``<bos> + pieces(text)
  + pieces("\\n")`` with underscores in the text replaced by spaces (as openpi does, so task names like
  ``insert_usb`` read as words); padding id 0 (Gemma's ``<pad>``); ``vocab_size`` is the model's (257152 for
  PaliGemma).
- without (or with :data:`BYTE`, ``"byte"``: asked for on purpose): ``ByteTokenizer`` (works offline, no files):
  ``vocab_size = 259``; id 0 = pad, 1 = bos, 2 = eos, byte ``b`` -> ``b + 3``; sequence = ``[bos] + utf8(text) +
  [eos]``.

``encode(text, max_len) -> (ids int32[max_len], mask bool[max_len])``: mask is True on real tokens; shorter
sequences are right-padded with the pad id; longer ones are truncated to the first ``max_len`` tokens (the eos /
newline is then dropped, as in openpi). Case is kept; leading/trailing whitespace is stripped and internal runs
of whitespace collapse to one space.
"""

from __future__ import annotations

import os
from typing import Protocol

import numpy as np
from jaxtyping import Bool, Int


class Tokenizer(Protocol):
    vocab_size: int
    pad_id: int

    def encode(self, text: str, max_len: int) -> tuple[Int[np.ndarray, " L"], Bool[np.ndarray, " L"]]: ...


def _clean(text: str) -> str:
    if not isinstance(text, str):
        raise TypeError(f"instruction must be a str, got {type(text).__name__}")
    return " ".join(text.split())


def _pad(ids: list[int], max_len: int, pad_id: int) -> tuple[np.ndarray, np.ndarray]:
    if max_len < 1:
        raise ValueError(f"max_len must be >= 1, got {max_len}")
    ids = ids[:max_len]
    out = np.full((max_len,), pad_id, np.int32)
    out[: len(ids)] = ids
    mask = np.zeros((max_len,), bool)
    mask[: len(ids)] = True
    return out, mask


class ByteTokenizer:
    """UTF-8 byte tokenizer: pad 0, bos 1, eos 2, byte b -> b + 3 (vocab 259)."""

    pad_id, bos_id, eos_id, offset = 0, 1, 2, 3
    vocab_size = 259

    def encode(self, text: str, max_len: int) -> tuple[Int[np.ndarray, " L"], Bool[np.ndarray, " L"]]:
        ids = [self.bos_id] + [b + self.offset for b in _clean(text).encode("utf-8")] + [self.eos_id]
        return _pad(ids, max_len, self.pad_id)

    def decode(self, ids: np.ndarray) -> str:
        return bytes(int(i) - self.offset for i in ids if int(i) >= self.offset).decode("utf-8", errors="replace")


class SentencePieceTokenizer:
    """A SentencePiece model file (e.g. PaliGemma's ``paligemma_tokenizer.model``)."""

    def __init__(self, path: str | os.PathLike):
        import sentencepiece as spm

        if not os.path.isfile(path):
            raise FileNotFoundError(f"{path}: SentencePiece model file not found")
        self._sp = spm.SentencePieceProcessor(model_file=str(path))
        self.vocab_size = int(self._sp.vocab_size())
        # Gemma's <pad> is 0; other models may define none (-1): pad with 0, the mask marks padding anyway.
        self.pad_id = max(int(self._sp.pad_id()), 0)
        self.path = str(path)

    def encode(self, text: str, max_len: int) -> tuple[Int[np.ndarray, " L"], Bool[np.ndarray, " L"]]:
        ids = list(self._sp.encode(_clean(text.replace("_", " ")), add_bos=True)) + list(self._sp.encode("\n"))
        return _pad(ids, max_len, self.pad_id)

    def decode(self, ids: np.ndarray) -> str:
        return self._sp.decode([int(i) for i in ids])


BYTE = "byte"  # a tokenizer_path that asks for the byte tokenizer explicitly (e.g. a full-size model from scratch)


def sentencepiece_path(path: str | os.PathLike | None) -> str | None:
    """The SentencePiece model file ``path`` names, or None when it asks for the byte tokenizer (None or
    :data:`BYTE`)."""
    return None if path is None or str(path) in ("", BYTE) else str(path)


def make_tokenizer(path: str | os.PathLike | None = None) -> ByteTokenizer | SentencePieceTokenizer:
    """SentencePiece tokenizer from ``path``, or the offline byte tokenizer when ``path`` is None or :data:`BYTE`."""
    sp = sentencepiece_path(path)
    return SentencePieceTokenizer(sp) if sp else ByteTokenizer()
