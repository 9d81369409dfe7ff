"""The originals' padded computation, kept only as a reference: every dialogue padded to all
utterance slots, every utterance to the full token width, every LSTM stepped over the padding.

Production models never run this: they encode flat, packed utterances (mhch.models.encoders). It
exists for the packed-vs-padded benchmark (benchmarks/bench_packed.py) and the equivalence tests,
which check that both layouts give the same outputs for the same weights (in eval mode; in
training the dropout masks are drawn over different layouts).
"""

from __future__ import annotations

import torch
from torch import nn

from mhch.data.batching import Batch
from mhch.models.base import MASK_FILL, MHCHModel
from mhch.models.dami import DAMI, _UtteranceInputs
from mhch.models.encoders import PackedBiLSTM, last_step, valid_steps
from mhch.models.rssn import RSSN, WordAttention


def run_padded(
    rnn: nn.LSTM, x: torch.Tensor, lengths: torch.Tensor, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Step the LSTM over every one of the ``width`` slots, then mask (an LSTM runner for
    :meth:`PackedBiLSTM.run_with`)."""
    out, _ = rnn(x)
    out = out * valid_steps(lengths, width, out.dtype)[..., None]
    return out, last_step(out, lengths)


def padded_bilstm(
    encoder: PackedBiLSTM, inputs: torch.Tensor, lengths: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``encoder``'s BiLSTM with both directions run over the padding."""
    return encoder.run_with(run_padded, inputs, lengths)


def padded_word_attention(
    attention: WordAttention, outputs: torch.Tensor, lengths: torch.Tensor, token_slots: int
) -> torch.Tensor:
    """RSSN's word attention on the full [N, token_slots, D] outputs: the original's softmax over
    every slot, padding included (docs/design/rssn.md D9). The masked option has no padding terms,
    so it is the production attention."""
    if attention.masked:
        return attention(outputs, lengths, token_slots)
    return attention.pool(torch.softmax(attention.logits(outputs), dim=-1), outputs)


class PaddedDAMI(DAMI):
    """DAMI computed as the original: B * slots utterance rows of ``token_slots`` tokens, both
    word-attention branches on every slot, the dialogue LSTM over all slots. Streaming and
    :meth:`utterance_vectors` stay the production ones."""

    def _utterance_grid(self, batch: Batch) -> torch.Tensor:
        bsz = batch.batch_size
        return self._encode_padded(self._slotted_inputs(batch)).view(bsz, self.config.slots, -1)

    def _dialogue_states(self, g: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        states, _ = self.dialogue_rnn(g)
        return states

    def _slotted_inputs(self, batch: Batch) -> _UtteranceInputs:
        """The original's layout: B * slots rows of token_slots tokens; empty slots have length 0."""
        flat = self._flat_inputs(batch)
        bsz, tmax = batch.mask.shape
        slots, width = self.config.slots, self.config.token_slots
        device = batch.mask.device
        rows = (torch.arange(bsz, device=device)[:, None] * slots + torch.arange(tmax, device=device))[
            batch.mask
        ]
        n_rows, lmax = bsz * slots, flat.token_ids.shape[1]

        def widen(x: torch.Tensor) -> torch.Tensor:
            out = x.new_zeros((n_rows, width) if x.dim() == 2 else (n_rows,))
            if x.dim() == 2:
                out[rows, :lmax] = x
            else:
                out[rows] = x
            return out

        return _UtteranceInputs(
            token_ids=widen(flat.token_ids),
            lengths=widen(flat.lengths),
            term_frequency=widen(flat.term_frequency),
            pos_ids=widen(flat.pos_ids),
            is_customer=widen(flat.is_customer),
            sentiment=widen(flat.sentiment),
        )

    def _encode_padded(self, inputs: _UtteranceInputs) -> torch.Tensor:
        """:meth:`DAMI._encode` on the slotted layout, the encoder stepping over the padding."""
        width = inputs.token_ids.shape[1]
        words = self._word_inputs(inputs.token_ids, inputs.pos_ids)
        outputs, final = padded_bilstm(self.utterance_encoder, words, inputs.lengths)
        valid = torch.arange(width, device=words.device)[None, :] < inputs.lengths[:, None]
        attended = self._attend_all_slots(words, outputs, valid, inputs)
        return self._utterance_vector(attended, final, inputs.sentiment)

    def _attend_all_slots(
        self, words: torch.Tensor, outputs: torch.Tensor, valid: torch.Tensor, inputs: _UtteranceInputs
    ) -> torch.Tensor:
        """The original: both branches on every token slot, each masked and softmaxed, summed."""
        difficulty = 1.0 - inputs.term_frequency
        customer = inputs.is_customer[:, None]
        agent_logits = self._branch_scores(words, difficulty, customer=False)
        customer_logits = self._branch_scores(words, difficulty, customer=True)
        agent_weights = torch.softmax(agent_logits.masked_fill(~valid | customer, MASK_FILL), dim=-1)
        customer_weights = torch.softmax(customer_logits.masked_fill(~valid | ~customer, MASK_FILL), dim=-1)
        if self.config.single_branch_attention:
            weights = torch.where(customer, customer_weights, agent_weights)
        else:
            weights = agent_weights + customer_weights
        return (weights[..., None] * outputs).sum(dim=1)


class PaddedRSSN(RSSN):
    """RSSN computed as the original: every slot and every token position goes through the
    encoder (B * slots rows of ``token_slots`` tokens). Streaming stays the production one."""

    def _utterance_grid(self, batch: Batch) -> torch.Tensor:
        c = self.config
        bsz, length = batch.mask.shape
        width = batch.token_ids.shape[1]
        ids = batch.token_ids.new_zeros(bsz, c.slots, c.token_slots)
        ids[:, :length][batch.mask] = nn.functional.pad(batch.token_ids, (0, c.token_slots - width))
        lengths = batch.token_lengths.new_zeros(bsz, c.slots)
        lengths[:, :length][batch.mask] = batch.token_lengths
        ids, lengths = ids.view(-1, c.token_slots), lengths.view(-1)
        outputs, final = padded_bilstm(self.token_encoder, self._embed_tokens(ids, lengths), lengths)
        attended = padded_word_attention(self.word_attention, outputs, lengths, c.token_slots)
        flat = torch.cat([attended, final], dim=-1)
        return self._finish_utterances(flat.view(bsz, c.slots, -1))


def padded_twin(model: MHCHModel) -> MHCHModel:
    """A :class:`PaddedDAMI` / :class:`PaddedRSSN` with ``model``'s weights and train/eval mode.
    Building it does not disturb the caller's random stream."""
    references: dict[type[MHCHModel], type[DAMI] | type[RSSN]] = {DAMI: PaddedDAMI, RSSN: PaddedRSSN}
    reference = references.get(type(model))
    if reference is None:
        raise TypeError(f"no padded reference for {type(model).__name__} (DAMI and RSSN have one)")
    assert isinstance(model, DAMI | RSSN)
    with torch.random.fork_rng(devices=[]):
        twin = reference(model.config, model.embedding.num_embeddings)  # type: ignore[arg-type]
    twin.load_state_dict(model.state_dict())
    twin.to(next(model.parameters()).device)
    return twin.train(model.training)
