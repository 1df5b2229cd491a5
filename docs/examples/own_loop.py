"""FGSF in a training loop of your own: a Q-network fitted by regression, scrubbed every 10
steps with noise shaped by the diagonal Fisher of the step's batch (the default, relative law).

Run it with ``python docs/examples/own_loop.py``; ``tests/test_docs.py`` does.
"""

import torch
from torch import nn

import fgsf
import fgsf.fisher

torch.manual_seed(0)
fgsf.manual_seed(0)  # the kernel's noise stream, for a reproducible run
critic = nn.Sequential(nn.Linear(8, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 1))
flat = fgsf.flatten_parameters(critic)  # every parameter and .grad a view of one buffer
optimiser = torch.optim.Adam(critic.parameters(), lr=3e-4)
law = {"segments": flat.segments()}  # the recommended law, per parameter tensor
inputs = torch.randn(1024, 8)
targets = inputs[:, :1].sin()

for step in range(1, 201):
    batch = torch.randint(0, len(inputs), (256,))
    obs, target = inputs[batch], targets[batch]
    flat.zero_grad()  # keeps every .grad a view of flat.grads
    loss = 0.5 * (critic(obs) - target).square().mean()
    loss.backward()
    optimiser.step()
    if step % 10 == 0:
        # The Monte-Carlo Fisher of this batch: targets drawn from N(Q(s), 1), so sample i's
        # gradient is ε_i ∂Q_i/∂θ; the sum over the batch, then its mean.
        eps = torch.randn(len(obs))
        fisher = fgsf.fisher.sum_grad_squared(critic, obs, lambda q: eps * q.squeeze(-1))
        stats = fgsf.scrub_(flat.params, fisher.div_(len(obs)), 5e-7, stats=True, **law)
    if step % 50 == 0:
        print(
            f"step {step}: loss {loss.item():.4f}, Tr(F) {stats.trace:.3g}, "
            f"median noise std {stats.std_quantile(0.5):.2e}, "
            f"{stats.capped_fraction:.0%} of the weights at the floor"
        )
