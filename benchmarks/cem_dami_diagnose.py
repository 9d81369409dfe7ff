"""Instrumented training of DAMI / CEM-DAMI(C) for the issue-17 collapse diagnosis.

The same loop as ``mhch.training.trainer`` (seeded, ``epoch_order``, coupled Adam, the model's
``on_epoch_start``), plus per-epoch diagnostics written as JSON lines:

- ``grad``: mean per-step gradient L2 norm per layer group of the DAMI backbone;
- ``grad_terms``: on the epoch's first batch, the gradient norm (all parameters) of the handoff
  NLL, of eta_c * L_c and of L_cpre separately;
- ``adam``: mean Adam second moment (exp_avg_sq) per layer group at the end of the epoch, and
  the mean |update| / lr over the epoch's first 5 steps;
- ``p1``: on validation (eval mode): mean p(transferable), the mean within-dialogue std, the
  std of the dialogue means, the fraction below 1e-6 / 1e-9, and the gold-label NLL;
- ``dead``: fraction of matching / combine ReLU units that are zero on every validation
  utterance; ``lstm``: fraction of dialogue-LSTM gate activations saturated (sigmoid gates
  < 0.01 or > 0.99, cell candidate |tanh| > 0.99);
- ``train_nll``: the training handoff NLL (computed in both phases), ``validation``: the
  trainer's validation metrics (AUC, F1, ...).

Usage (one thread; Clothing fold 0 needs MHCH_DATA_DIR):
    python benchmarks/cem_dami_diagnose.py --model cem-dami-c --data clothing --batch-size 32 \
        --epochs 30 --seed 0 --out diag.jsonl [--param 'remedy="reset_optimizer"']
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import torch

from mhch.catalog import build_model
from mhch.cem.cost import cost_loss, cost_pretrain_loss
from mhch.data.batching import Batch, iterate_batches
from mhch.evaluation.evaluate import evaluate
from mhch.models.base import handoff_nll
from mhch.training.config import RunConfig
from mhch.training.data import prepare_data
from mhch.training.trainer import _seed_everything, epoch_order

GROUPS = (
    "embedding",
    "utterance_encoder",
    "agent_attention",
    "customer_attention",
    "matching",
    "dialogue_rnn",
    "context_weight",
    "combine",
    "output_layer",
)


def group_of(name: str) -> str:
    name = name.removeprefix("backbone.")
    for group in GROUPS:
        if name.startswith(group):
            return group
    return "other"


def dami_of(model: torch.nn.Module) -> Any:
    return getattr(model, "backbone", model)


@torch.no_grad()
def internals(model: torch.nn.Module, batch: Batch) -> dict[str, torch.Tensor]:
    """Eval-mode DAMI internals on one batch: matching / combine pre-activations of real
    utterances and the dialogue-LSTM gate activations."""
    dami = dami_of(model)
    z = dami._utterance_grid(batch)
    slots = z.shape[1]
    similarity = torch.bmm(z, z.transpose(1, 2))
    earlier = torch.ones(slots, slots, dtype=torch.bool).tril(diagonal=-1)
    similarity = similarity.masked_fill(~earlier, 0.0)
    pre_match = dami.matching(torch.cat([z, similarity], dim=-1))
    g = torch.relu(pre_match)
    lengths = batch.dialogue_lengths
    states = dami._dialogue_states(g, lengths)
    in_dialogue = torch.arange(slots)[None, :] < lengths[:, None]
    previous = torch.cat([torch.zeros_like(states[:, :1]), states[:, :-1]], dim=1)
    rnn = dami.dialogue_rnn
    gates = g @ rnn.weight_ih_l0.T + rnn.bias_ih_l0 + previous @ rnn.weight_hh_l0.T + rnn.bias_hh_l0
    i, f, c, o = gates.chunk(4, dim=-1)
    logits = states @ dami.context_weight @ states.transpose(1, 2)
    logits = logits.masked_fill(~in_dialogue[:, :, None], -(2.0**32 - 1))
    future = torch.ones(slots, slots, dtype=torch.bool).triu(diagonal=1)
    logits = logits.masked_fill(future, 0.0 if dami.config.mode == "faithful" else -(2.0**32 - 1))
    context = torch.bmm(torch.softmax(logits, dim=-1), states)
    pre_combine = dami.combine(torch.cat([context, states], dim=-1))
    keep = in_dialogue
    return {
        "match": pre_match[keep],
        "combine": pre_combine[keep],
        "sig_gates": torch.sigmoid(torch.cat([i, f, o], dim=-1)[keep]),
        "cell": torch.tanh(c[keep]),
    }


def validation_stats(model: torch.nn.Module, dialogues: list, truncation: Any) -> dict[str, Any]:
    model.eval()
    p1_all, within, means, nll = [], [], [], []
    match, combine, sig, cell = [], [], [], []
    with torch.no_grad():
        for batch in iterate_batches(dialogues, 64, truncation):
            out = model(batch)
            p1 = out.handoff_probs[..., 1]
            nll.append(float(handoff_nll(out.handoff_probs, batch)) * batch.batch_size)
            for b in range(batch.batch_size):
                row = p1[b, : int(batch.dialogue_lengths[b])]
                p1_all.append(row)
                within.append(float(row.std(unbiased=False)))
                means.append(float(row.mean()))
            parts = internals(model, batch)
            match.append(parts["match"])
            combine.append(parts["combine"])
            sig.append(parts["sig_gates"])
            cell.append(parts["cell"])
    p = torch.cat(p1_all)
    m, c = torch.cat(match), torch.cat(combine)
    s, g = torch.cat(sig), torch.cat(cell)
    return {
        "p1": {
            "mean": float(p.mean()),
            "min": float(p.min()),
            "max": float(p.max()),
            "within_std": sum(within) / len(within),
            "across_std": float(torch.tensor(means).std(unbiased=False)),
            "below_1e-6": float((p < 1e-6).float().mean()),
            "above_1-1e-6": float((p > 1 - 1e-6).float().mean()),
        },
        "val_nll": sum(nll) / len(dialogues),
        "dead": {
            "matching": float(((m > 0).sum(dim=0) == 0).float().mean()),
            "combine": float(((c > 0).sum(dim=0) == 0).float().mean()),
            "matching_active_frac": float((m > 0).float().mean()),
            "combine_active_frac": float((c > 0).float().mean()),
        },
        "lstm": {
            "sigmoid_saturated": float(((s < 0.01) | (s > 0.99)).float().mean()),
            "cell_saturated": float((g.abs() > 0.99).float().mean()),
        },
    }


def grad_norm(loss: torch.Tensor, params: list[torch.nn.Parameter]) -> float:
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return math.sqrt(sum(float((g**2).sum()) for g in grads if g is not None))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fold", type=int, default=0)
    ap.add_argument("--epochs", type=int)
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--lr", type=float)
    ap.add_argument("--param", action="append", default=[], help="key=JSON value, as mhch train")
    ap.add_argument("--reset-optimizer-at", type=int, help="epoch at whose start Adam is recreated")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)

    params = {}
    for item in args.param:
        key, _, value = item.partition("=")
        params[key] = json.loads(value)
    config = RunConfig(
        model=args.model,
        model_params=params,
        data=args.data,
        seed=args.seed,
        fold=args.fold,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
    ).resolved()
    _seed_everything(config.seed)
    data = prepare_data(config)
    model, _ = build_model(config.model, config.model_params, data.data_info)
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    params_list = [p for _, p in named]
    assert config.lr is not None and config.weight_decay is not None
    optimizer = torch.optim.Adam(params_list, lr=config.lr, weight_decay=config.weight_decay)
    train = list(data.split.train)
    validation = list(data.split.validation)
    truncation = model.truncation
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text("")
    settings = getattr(model, "settings", None)
    eta_c = settings.eta_c if settings is not None else 0.0
    assert config.epochs is not None and config.batch_size is not None
    for epoch in range(1, config.epochs + 1):
        started = time.perf_counter()
        # The trainer's contract: a True return clears the optimiser state.
        reset = bool(model.on_epoch_start(epoch)) or args.reset_optimizer_at == epoch
        if reset:
            optimizer = torch.optim.Adam(params_list, lr=config.lr, weight_decay=config.weight_decay)
        model.train()
        sums = {g: 0.0 for g in (*GROUPS, "other")}
        steps, total, nll_sum, update_ratio = 0, 0.0, 0.0, []
        terms_norm: dict[str, float] = {}
        order = epoch_order(len(train), config.seed, epoch)
        for batch in iterate_batches(train, config.batch_size, truncation, order=order):
            out = model(batch)
            terms = model.loss(out, batch)
            if steps == 0:
                terms_norm = {
                    "nll": grad_norm(handoff_nll(out.handoff_probs, batch), params_list),
                    "eta_c_cost": grad_norm(eta_c * cost_loss(out.handoff_probs, batch, "mean"), params_list)
                    if eta_c
                    else 0.0,
                    "cpre": grad_norm(cost_pretrain_loss(out.handoff_probs, batch, "dialogue"), params_list),
                }
            nll_sum += float(handoff_nll(out.handoff_probs.detach(), batch))
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            per_group = {g: 0.0 for g in sums}
            for name, p in named:
                if p.grad is not None:
                    per_group[group_of(name)] += float((p.grad**2).sum())
            for g in sums:
                sums[g] += math.sqrt(per_group[g])
            before = [p.detach().clone() for p in params_list] if steps < 5 else None
            optimizer.step()
            if before is not None:
                moved = sum(
                    float((p.detach() - b).abs().sum()) for p, b in zip(params_list, before, strict=True)
                )
                update_ratio.append(moved / sum(p.numel() for p in params_list) / config.lr)
            steps += 1
            total += float(terms.total.detach())
        adam: dict[str, float] = {}
        counts: dict[str, int] = {}
        for name, p in named:
            state = optimizer.state.get(p, {})
            if "exp_avg_sq" in state:
                g = group_of(name)
                adam[g] = adam.get(g, 0.0) + float(state["exp_avg_sq"].sum())
                counts[g] = counts.get(g, 0) + p.numel()
        record = {
            "epoch": epoch,
            "pretraining": bool(getattr(model, "pretraining", False)),
            "optimizer_reset": reset,
            "train_loss": total / steps,
            "train_nll": nll_sum / steps,
            "grad": {g: v / steps for g, v in sums.items() if v},
            "grad_terms": terms_norm,
            "adam_v": {g: adam[g] / counts[g] for g in adam},
            "update_over_lr_first5": update_ratio,
            **validation_stats(model, validation, truncation),
            "validation": evaluate(model, validation, truncation, config.threshold),
            "seconds": round(time.perf_counter() - started, 1),
        }
        with out_path.open("a") as fh:
            fh.write(json.dumps(record) + "\n")
        print(
            f"ep {epoch:2d} pre={record['pretraining']!s:5} loss {record['train_loss']:.4f} "
            f"nll {record['train_nll']:.4f} auc {record['validation'].get('auc', float('nan')):.3f} "
            f"f1 {record['validation'].get('f1', float('nan')):.3f} p1 {record['p1']['mean']:.3f} "
            f"w {record['p1']['within_std']:.3f} a {record['p1']['across_std']:.3f} "
            f"dead m/c {record['dead']['matching']:.2f}/{record['dead']['combine']:.2f} "
            f"upd {max(update_ratio) if update_ratio else 0:.2f} ({record['seconds']}s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
