"""The noisy layer of noisy nets with Fortunato et al.'s factorised initialisation.

Fortunato et al. (2018, section 3.2) initialise a factorised noisy layer with ``mu ~ U[-1/sqrt(p), 1/sqrt(p)]``
and ``sigma = sigma_0 / sqrt(p)`` for the weights *and* the biases, ``p`` the layer's input width. TorchRL's
``NoisyLinear`` sets the bias's ``sigma`` to ``sigma_0 / sqrt(out_features)`` instead: for QT-Opt's
one-output head that is ``sigma_0`` itself, ``sqrt(p)`` = 16x Fortunato's at a 256-wide torso, so the bias
noise alone would dominate the sigma sweep of the paper's Fig. 3. ``FactorisedNoisyLinear`` keeps
TorchRL's layer (its factorised noise, its exploration-type switch) and corrects the initialisation.
"""
from __future__ import annotations

import math

from torchrl.modules import NoisyLinear


class FactorisedNoisyLinear(NoisyLinear):
    """TorchRL's factorised-Gaussian ``NoisyLinear`` with ``sigma_b = sigma_0 / sqrt(in_features)``.

    Args:
        in_features, out_features: the layer's widths.
        std_init: ``sigma_0`` (``exploration.sigma_init``): weights and biases start at ``sigma_0 / sqrt(in)``.
        **kwargs: ``NoisyLinear``'s other arguments.
    """

    def reset_parameters(self) -> None:
        super().reset_parameters()
        if self.bias_mu is not None:
            self.bias_sigma.data.fill_(self.std_init / math.sqrt(self.in_features))
