"""Configurable tensordict keys for the modules, the TorchRL way (constructor arguments or ``set_keys``)."""

from __future__ import annotations

from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key


class KeyedModule(TensorDictModuleBase):
    """A ``TensorDictModuleBase`` whose keys live in ``self._keys`` and can be changed with :meth:`set_keys`.

    Subclasses fill ``self._keys`` (a dict name -> key) in ``__init__`` via :meth:`_init_keys` and
    implement :meth:`_key_lists` returning ``(in_keys, out_keys)`` from the current keys.
    """

    def _init_keys(self, **keys: NestedKey) -> None:
        self._keys = {name: unravel_key(key) for name, key in keys.items()}
        self._refresh_keys()

    def _key_lists(self) -> tuple[list, list]:
        raise NotImplementedError

    def _refresh_keys(self) -> None:
        self.in_keys, self.out_keys = self._key_lists()

    def key(self, name: str) -> NestedKey:
        """The tensordict key currently used for ``name``."""
        return self._keys[name]

    def set_keys(self, **keys: NestedKey) -> "KeyedModule":
        """Change keys by name, e.g. ``set_keys(context="z")``; returns ``self``.

        Raises:
            ValueError: for a name that is not one of this module's keys.
        """
        for name, key in keys.items():
            if name not in self._keys:
                raise ValueError(f"unknown key name {name!r}; valid names: {', '.join(self._keys)}")
            self._keys[name] = unravel_key(key)
        self._refresh_keys()
        return self
