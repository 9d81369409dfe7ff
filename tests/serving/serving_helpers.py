"""Test helpers for the serving tests: a tiny causal model with a user state, a
LoadedRun built around it, tiny real training runs, and a real uvicorn server on a free
loopback port. (A plain module, not conftest.py: several test folders have a conftest and
``from conftest import`` would pick up the wrong one.)"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mhch.data.batching import Batch, Truncation
from mhch.data.splits import Split
from mhch.models.base import MHCHModel, ModelOutput
from mhch.models.registry import DataInfo
from mhch.training.config import RunConfig
from mhch.training.rundir import LoadedRun

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "raw_dialogues.jsonl"
TRUNCATION = Truncation(max_utterances=6, max_tokens=12)


class TinyCausalModel(MHCHModel):
    """Mean token embedding + role -> GRU cell over utterances -> handoff and user-state heads.
    Causal by construction; the stream state is the GRU hidden vector."""

    is_causal = True

    def __init__(self, vocab_size: int, dim: int = 8) -> None:
        super().__init__()
        self.tokens = nn.EmbeddingBag(vocab_size, dim, mode="mean", padding_idx=0)
        self.role = nn.Embedding(2, dim)
        self.tf = nn.Linear(1, dim, bias=False)
        self.cell = nn.GRUCell(dim, dim)
        self.handoff = nn.Linear(dim, 2)
        self.user = nn.Linear(dim, 3)
        self.dim = dim

    @property
    def truncation(self) -> Truncation:
        return TRUNCATION

    def _flat(self, batch: Batch) -> torch.Tensor:
        x = self.tokens(batch.token_ids) + self.role(batch.is_customer[batch.mask].long())
        if batch.term_frequency is not None:  # uses a DAMI feature so features must flow through
            x = x + self.tf(batch.term_frequency.sum(dim=1, keepdim=True))
        return x

    def _heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.softmax(self.handoff(h), dim=-1), torch.softmax(self.user(h), dim=-1)

    def forward(self, batch: Batch) -> ModelOutput:
        grid = self._flat(batch).new_zeros(*batch.mask.shape, self.dim)
        grid[batch.mask] = self._flat(batch)
        h = grid.new_zeros(batch.batch_size, self.dim)
        states = []
        for t in range(batch.max_dialogue_length):
            h = torch.where(batch.mask[:, t : t + 1], self.cell(grid[:, t], h), h)
            states.append(h)
        handoff, user = self._heads(torch.stack(states, dim=1))
        return ModelOutput(handoff_probs=handoff, extras={"user_state": user})

    def init_stream(self) -> torch.Tensor:
        return torch.zeros(1, self.dim)

    def stream_step(self, state: torch.Tensor, utterance: Batch) -> tuple[ModelOutput, torch.Tensor]:
        h = self.cell(self._flat(utterance), state)
        handoff, user = self._heads(h.unsqueeze(1))
        return ModelOutput(handoff_probs=handoff, extras={"user_state": user}), h


class FutureLeakingModel(TinyCausalModel):
    is_causal = False

    def describe(self) -> dict[str, Any]:
        return {"mode": "faithful"}

    def init_stream(self) -> torch.Tensor:
        raise NotImplementedError("faithful mode is not causal; train with mode=causal to serve live")


@dataclass
class TinyRun:
    run: LoadedRun
    split: Split  # prepared (token ids filled)
    raw_split: Split  # as read


def make_loaded_run(model: MHCHModel, vocab: Any, data_info: DataInfo, tmp: Path, **over: Any) -> LoadedRun:
    fields: dict[str, Any] = {
        "run_dir": tmp,
        "config": RunConfig(model="tiny-causal", data=str(FIXTURE), text={}),
        "model": model,
        "model_config": None,
        "data_info": data_info,
        "vocab": vocab,
        "threshold": 0.5,
        "meta": {"seed": 0, "note": "built by tests"},
        "truncation": TRUNCATION,
        "metrics": None,
    }
    fields.update(over)
    return LoadedRun(**fields)


class LiveServer:
    """uvicorn serving ``app`` on 127.0.0.1 at a free port, in a background thread."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.sock.close()


def train_tiny_dami(run_dir: Path, mode: str, fold: int = 0) -> Path:
    """One epoch of a tiny DAMI on the raw-text fixture (jieba tokens, TF, POS, SnowNLP). Fold 0's
    validation dialogue has no transfer; fold 1's has 3 (to choose a threshold on)."""
    from mhch.training.trainer import train_run

    config = RunConfig(
        model="dami",
        data=str(FIXTURE),
        epochs=1,
        fold=fold,
        n_folds=3,
        text={"min_count": 1},
        model_params={"embedding_dim": 8, "rnn_dim": 8, "dense_dim": 8, "mode": mode},
    )
    train_run(config, run_dir, progress=False)
    return run_dir
