"""Task-text tokenizers: strings -> (tokens (B, L) int64, mask (B, L) bool), right-padded to L.

`ByteTokenizer` (UTF-8 bytes; needs no files) serves the small policy, and pi0 when it runs with
random weights in tests. `HFTokenizer` wraps the PaliGemma tokenizer a pretrained pi0 was trained
with, loaded from local files only (LeRobot's pi0 processor appends a newline to the task).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cache_schemas.errors import G3VLAError


class ByteTokenizer:
    name = "bytes"  # what the policy file records (trainer/policy_file.py)
    vocab_size = 257  # 0 is padding; byte b is token b + 1

    def __init__(self, max_length: int = 48):
        self.max_length = max_length

    def __call__(self, texts: list[str]) -> tuple[np.ndarray, np.ndarray]:
        tokens = np.zeros((len(texts), self.max_length), np.int64)
        for i, text in enumerate(texts):
            b = np.frombuffer(text.encode("utf-8")[: self.max_length], np.uint8).astype(np.int64) + 1
            tokens[i, : len(b)] = b
        return tokens, tokens != 0


class HFTokenizer:
    def __init__(self, name_or_path: str | Path, max_length: int = 48, newline: bool = True):
        from transformers import AutoTokenizer

        try:
            self.tokenizer = AutoTokenizer.from_pretrained(str(name_or_path), local_files_only=True)
        except Exception as exc:  # noqa: BLE001 -- transformers raises many types for a missing tokenizer
            raise G3VLAError(
                f"cannot load the tokenizer '{name_or_path}' from local files ({type(exc).__name__}); "
                "put the PaliGemma tokenizer files beside the pi0 checkpoint or in the Hugging Face cache"
            ) from None
        self.name = str(name_or_path)
        self.max_length = max_length
        self.newline = newline

    def __call__(self, texts: list[str]) -> tuple[np.ndarray, np.ndarray]:
        texts = [t if (not self.newline or t.endswith("\n")) else t + "\n" for t in texts]
        enc = self.tokenizer(
            texts, max_length=self.max_length, padding="max_length", truncation=True, padding_side="right", return_tensors="np"
        )
        return enc["input_ids"].astype(np.int64), enc["attention_mask"].astype(bool)
