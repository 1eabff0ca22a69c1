"""PaliGemma's prompt tokenizer as pi0 uses it (openpi ``PaligemmaTokenizer``).

The task string is cleaned (``strip``, ``_`` and newlines -> spaces), encoded with BOS, and
the newline token(s) that end a PaliGemma prompt are appended; the ids are cut or padded to
``max_len`` (pi0: 48) and padded positions are masked out.  The SentencePiece model comes from
a given file (PaliGemma's ``tokenizer.model``; tests train a tiny one locally).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import Tensor

from moss_core.vlm.requirements import require

PI0_MAX_TOKENS = 48


class PromptTokenizer:
    """task strings -> ids [B, L] long, mask [B, L] bool, with L = max_len."""

    def __init__(self, path: str | os.PathLike, max_len: int = PI0_MAX_TOKENS):
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"tokenizer model {path} does not exist (a SentencePiece .model file)")
        if max_len < 2:
            raise ValueError(f"tokenizer max_len must be >= 2 (BOS + newline), got {max_len}")
        spm = require("sentencepiece", "the PaliGemma tokenizer")
        self.path, self.max_len = path, max_len
        self.sp = spm.SentencePieceProcessor(model_file=str(path))
        self.vocab_size = self.sp.get_piece_size()
        self._newline = self.sp.encode("\n")

    def ids(self, task: str) -> list[int]:
        """One prompt -> its token ids (untruncated): [BOS] + encode(cleaned) + encode("\\n")."""
        cleaned = str(task).strip().replace("_", " ").replace("\n", " ")
        return self.sp.encode(cleaned, add_bos=True) + self._newline

    def __call__(self, tasks: list[str], device=None) -> tuple[Tensor, Tensor]:
        ids = torch.zeros(len(tasks), self.max_len, dtype=torch.long)
        mask = torch.zeros(len(tasks), self.max_len, dtype=torch.bool)
        for i, task in enumerate(tasks):
            row = self.ids(task)[: self.max_len]
            ids[i, : len(row)] = torch.tensor(row, dtype=torch.long)
            mask[i, : len(row)] = True
        return ids.to(device), mask.to(device)
