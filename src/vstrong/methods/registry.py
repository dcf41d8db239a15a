"""The method registry: one :class:`Method` per traversability method, by name.

A method declares its name, its model class (which follows :class:`MethodModel`), the
config its training takes (``vstrong train NAME`` builds its flags from it), its fit
(train) function and how a model is rebuilt from a checkpoint. Everything that handles
"any method" (``train_method``, the one checkpoint writer / reader, the Predictor, the
``train`` command, the paper experiment) looks the method up here instead of naming it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from torch import Tensor, nn

from vstrong.logs import Log
from vstrong.models.encoders import Encoder
from vstrong.models.errors import CheckpointError
from vstrong.models.model import ModelConfig
from vstrong.training.config import TrainConfig
from vstrong.training.trainer import TrainResult


@runtime_checkable
class MethodModel(Protocol):
    """What every method's model offers (V-STRONG's ``TraversabilityModel`` and the
    baselines' models alike), so the Predictor, evaluation and export run any of them."""

    encoder: Encoder
    """The frozen image encoder; its ``meta`` gives the input normalisation."""

    @property
    def input_size(self) -> tuple[int, int]:
        """``(W, H)`` of the model input."""
        ...

    def forward(self, x: Tensor) -> Tensor:
        """``(B, 3, H, W)`` normalised image -> ``(B, H, W)`` score in [-1, 1], high =
        traversable."""
        ...

    def trainable_state_dict(self) -> dict[str, Tensor]:
        """What a checkpoint stores: every tensor but the frozen encoder's."""
        ...


Logs = Sequence[str | Path | Log]
FitFn = Callable[..., TrainResult]
"""``fit(config, logs, out, *, resume=True, progress=True) -> TrainResult``, ``config`` an
instance of the method's ``config_class``."""


@dataclass(frozen=True)
class Method:
    """One traversability method.

    Attributes:
        name: registry name (``model.yaml``'s ``method``, ``vstrong train NAME``).
        label: display name (tables).
        model_class: the model (a :class:`MethodModel`).
        config_class: the dataclass ``fit`` trains from; ``vstrong train NAME`` offers its
            fields as ``--config.*`` flags.
        fit: trains into a run folder; see :data:`FitFn`.
        from_train_config: the method's config from a V-STRONG ``TrainConfig`` (its shared
            parts) and the method's own settings (None: defaults); what
            :func:`vstrong.methods.train_method` trains from.
        settings_class: the dataclass of the model's own settings stored in ``model.yaml``
            (under ``baseline:``), or None.
        build: a fresh model from a ``ModelConfig`` and its settings (None when the method
            has no settings class); the checkpoint reader loads the tensors into it.
        describe: ``model -> (ModelConfig, settings or None)``, what the writer records.
        metadata: ``model -> extra string metadata`` of the weights file.
        flags: short flags of ``vstrong train NAME`` -> the dotted config key they set
            (``"lr": "optim.lr"``).
        load: replaces the generic reader for a method with checks of its own
            (``load(folder, encoder_weights) -> model``), or None.
        ignored: dotted keys of ``config_class`` the method does not use; ``vstrong
            train NAME`` refuses a value other than the default for them instead of
            ignoring it.
    """

    name: str
    label: str
    model_class: type[nn.Module]
    config_class: type
    fit: FitFn
    from_train_config: Callable[[TrainConfig, Any], Any]
    build: Callable[[ModelConfig, Any], nn.Module]
    settings_class: type | None = None
    describe: Callable[[nn.Module], tuple[ModelConfig, Any]] = field(
        default=lambda m: (m.model_config, m.config)  # the baselines' attribute names
    )
    metadata: Callable[[nn.Module], dict[str, str]] = field(default=lambda m: {})
    flags: Mapping[str, str] = field(default_factory=dict)
    load: Callable[[Path, str | Path | None], nn.Module] | None = None
    ignored: tuple[str, ...] = ()


class UnknownMethodError(CheckpointError, ValueError):
    """A method name that is not registered."""


_REGISTRY: dict[str, Method] = {}


def register_method(method: Method, replace: bool = False) -> Method:
    """Add ``method`` to the registry (``replace`` to redefine a name); returns it."""
    if method.name in _REGISTRY and not replace:
        raise ValueError(f"method {method.name!r} is already registered")
    _REGISTRY[method.name] = method
    return method


def unregister_method(name: str) -> None:
    """Remove a method (tests that register one of their own)."""
    _REGISTRY.pop(name, None)


def method_names() -> tuple[str, ...]:
    """The registered methods, in registration order."""
    return tuple(_REGISTRY)


def get_method(name: str) -> Method:
    """The method called ``name``.

    Raises:
        UnknownMethodError: no such method (the message lists the known ones).
    """
    try:
        return _REGISTRY[name]
    except KeyError:
        known = ", ".join(_REGISTRY)
        raise UnknownMethodError(f"unknown method {name!r}; known methods: {known}") from None


def method_of_model(model: nn.Module) -> Method:
    """The method whose model class ``model`` is an instance of."""
    for method in _REGISTRY.values():
        if isinstance(model, method.model_class):
            return method
    raise TypeError(f"{type(model).__name__} is not the model of a registered method")
