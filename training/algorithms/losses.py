"""A loss TorchRL does not ship: TD3 with the paper's lab's actor loss, -min(Q1, Q2).

TorchRL's TD3Loss (as the TD3 paper) trains the actor on the first critic alone: `loss_actor =
-(state_action_value_actor[0])`. The paper's lab trained it on the smaller of the two
(cares_reinforcement_learning 4e7fdcd, TD3.train_policy: `actor_q_values =
torch.minimum(actor_q_one, actor_q_two); actor_loss = -actor_q_values.mean()`, until cbb6676 of
2023-10-31). Everything else, critic loss and targets included, is TorchRL's.
"""

from __future__ import annotations

import torch
from torchrl.objectives import TD3Loss


class MinQTD3Loss(TD3Loss):
    """TD3Loss whose actor loss is -min(Q1, Q2) (per sample, then TorchRL's reduction)."""

    def actor_loss(self, tensordict) -> tuple[torch.Tensor, dict]:
        weights = self._maybe_get_priority_weight(tensordict)
        td_actor = tensordict.select(*self.actor_network.in_keys, strict=False)
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            td_actor = self.actor_network(td_actor)
        td_q = td_actor.select(*self.qvalue_network.in_keys, strict=False).expand(
            self.num_qvalue_nets, *td_actor.batch_size)
        q = self._vmap_qvalue_network00(td_q, self._cached_detach_qvalue_network_params) \
            .get(self.tensor_keys.state_action_value).squeeze(-1)
        loss_actor = self._reduce_loss(-q.min(0).values, tensordict=tensordict, weights=weights)
        self._clear_weakrefs(tensordict, "actor_network_params", "qvalue_network_params",
                             "target_actor_network_params", "target_qvalue_network_params")
        return loss_actor, {"state_action_value_actor": q.detach()}
