"""A small fully connected network in numpy, with its own backward pass and optimizers.

Q with function approximation needs only a few hundred weights for the
classic-control envs, so a hand-written network keeps torch out of
``requirements.txt``: ReLU hidden layers, a linear output layer (with no
hidden layer it is the linear model over the features), an explicit
gradient that a finite-difference test checks, and Adam or plain SGD. Every
random draw comes from the generator it is given (DESIGN rule 8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ['MLP', 'Adam', 'SGD', 'make_optimizer']


@dataclass
class _Cache:
    """What the forward pass keeps for the backward pass: the input of every layer."""

    inputs: list[np.ndarray]


class MLP:
    """y = W_L relu(... relu(W_1 x + b_1) ...) + b_L, on rows of x."""

    def __init__(self, sizes: list[int], rng: np.random.Generator) -> None:
        """Build with He-scaled normal weights and zero biases.

        :param sizes: input size, hidden sizes, output size.
        :param rng: the generator the initial weights are drawn from.
        """
        self.weights = [
            rng.normal(0.0, np.sqrt(2.0 / fan_in), (fan_in, fan_out))
            for fan_in, fan_out in zip(sizes[:-1], sizes[1:])
        ]
        self.biases = [np.zeros(fan_out) for fan_out in sizes[1:]]

    @property
    def parameters(self) -> list[np.ndarray]:
        """Weights and biases, layer by layer, in the order the gradients come."""
        return [array for pair in zip(self.weights, self.biases) for array in pair]

    def assign(self, parameters: list[np.ndarray]) -> None:
        """Take a copy of parameters in the order of ``parameters``."""
        self.weights = [np.array(array, dtype=np.float64) for array in parameters[0::2]]
        self.biases = [np.array(array, dtype=np.float64) for array in parameters[1::2]]

    def copy_from(self, other: MLP) -> None:
        self.assign(other.parameters)

    def __call__(self, inputs: np.ndarray) -> np.ndarray:
        return self.forward(inputs)[0]

    def forward(self, inputs: np.ndarray) -> tuple[np.ndarray, _Cache]:
        """Outputs for rows of ``inputs``, and the cache ``backward`` needs."""
        layer_inputs = []
        hidden = inputs
        last = len(self.weights) - 1
        for index, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            layer_inputs.append(hidden)
            hidden = hidden @ weight + bias
            if index < last:
                hidden = np.maximum(hidden, 0.0)
        return hidden, _Cache(layer_inputs)

    def backward(self, cache: _Cache, output_gradient: np.ndarray) -> list[np.ndarray]:
        """Gradients of a loss with d loss / d output = ``output_gradient``, as ``parameters`` orders them."""
        gradients: list[np.ndarray] = []
        upstream = output_gradient
        for index in range(len(self.weights) - 1, -1, -1):
            layer_input = cache.inputs[index]
            gradients += [upstream.sum(axis=0), layer_input.T @ upstream]
            if index:
                # layer_input is the ReLU output of the layer below: its slope is 1 where positive.
                upstream = (upstream @ self.weights[index].T) * (layer_input > 0.0)
        return gradients[::-1]


class SGD:
    """Plain gradient descent, the course notes' update w -= alpha * gradient."""

    def __init__(self, learning_rate: float) -> None:
        self.learning_rate = learning_rate

    def step(self, parameters: list[np.ndarray], gradients: list[np.ndarray]) -> None:
        for parameter, gradient in zip(parameters, gradients):
            parameter -= self.learning_rate * gradient


class Adam:
    """Adam (Kingma and Ba, 2015) with bias-corrected moment estimates."""

    def __init__(self, learning_rate: float, beta1: float = 0.9, beta2: float = 0.999,
                 epsilon: float = 1e-8) -> None:
        self.learning_rate = learning_rate
        self.beta1, self.beta2, self.epsilon = beta1, beta2, epsilon
        self.count = 0
        self.first: list[np.ndarray] = []
        self.second: list[np.ndarray] = []

    def step(self, parameters: list[np.ndarray], gradients: list[np.ndarray]) -> None:
        if not self.first:
            self.first = [np.zeros_like(p) for p in parameters]
            self.second = [np.zeros_like(p) for p in parameters]
        self.count += 1
        scale = self.learning_rate * np.sqrt(1.0 - self.beta2**self.count) / (1.0 - self.beta1**self.count)
        for parameter, gradient, first, second in zip(parameters, gradients, self.first, self.second):
            first += (1.0 - self.beta1) * (gradient - first)
            second += (1.0 - self.beta2) * (gradient * gradient - second)
            parameter -= scale * first / (np.sqrt(second) + self.epsilon)


def make_optimizer(name: str, learning_rate: float) -> Adam | SGD:
    """The optimizer a config names: ``adam`` or ``sgd``."""
    return Adam(learning_rate) if name == 'adam' else SGD(learning_rate)
