"""3-vectors as three separate components (structure of arrays) for the per-pixel shaders.

A `V3` holds x, y, z of any (equal or broadcastable) shapes: scalars inside a vmap over pixels, (pixels,) blocks
inside the Pallas kernel. Written this way the shader never builds a (..., 3) array, so it lowers to Triton (whose
blocks must have power-of-two sizes) and XLA has no (N, 3) <-> (3, N) transposes to insert. Arithmetic is
component-wise and keeps Python's left-to-right order, so a shader ported from (3,)-array code computes the same
floats bit for bit.
"""

from __future__ import annotations

import operator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class V3(NamedTuple):
  x: Any
  y: Any
  z: Any

  @classmethod
  def of(cls, a) -> V3:
    """From anything indexable by 0, 1, 2 on its first axis: a (3,) array, a V3, a kernel parameter leaf."""
    return a if isinstance(a, V3) else cls(a[0], a[1], a[2])

  def stack(self, axis: int = -1) -> jax.Array:
    return jnp.stack(jnp.broadcast_arrays(self.x, self.y, self.z), axis)

  def _binary(self, other, op) -> V3:
    if isinstance(other, V3):
      return V3(op(self.x, other.x), op(self.y, other.y), op(self.z, other.z))
    return V3(op(self.x, other), op(self.y, other), op(self.z, other))

  def _rbinary(self, other, op) -> V3:
    return V3(op(other, self.x), op(other, self.y), op(other, self.z))

  # tuple's + and * (concatenation, repetition) are replaced by component-wise arithmetic
  def __add__(self, o): return self._binary(o, operator.add)  # noqa: E704
  def __radd__(self, o): return self._rbinary(o, operator.add)  # noqa: E704
  def __sub__(self, o): return self._binary(o, operator.sub)  # noqa: E704
  def __rsub__(self, o): return self._rbinary(o, operator.sub)  # noqa: E704
  def __mul__(self, o): return self._binary(o, operator.mul)  # noqa: E704
  def __rmul__(self, o): return self._rbinary(o, operator.mul)  # noqa: E704
  def __truediv__(self, o): return self._binary(o, operator.truediv)  # noqa: E704
  def __neg__(self): return V3(-self.x, -self.y, -self.z)  # noqa: E704

  def map(self, fn) -> V3:
    return V3(fn(self.x), fn(self.y), fn(self.z))


def dot(a: V3, b: V3):
  return a.x * b.x + a.y * b.y + a.z * b.z


def cross(a: V3, b: V3) -> V3:
  """jnp.cross's formula, component by component."""
  return V3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)


def where(cond, a, b) -> V3:
  a, b = V3.of(a), V3.of(b)
  return V3(jnp.where(cond, a.x, b.x), jnp.where(cond, a.y, b.y), jnp.where(cond, a.z, b.z))
