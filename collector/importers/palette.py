"""The Atari Grand Challenge's screens in ALE's colours.

The AGC was played on javatari.js, whose NTSC palette is not ALE's (Stella's): the same TIA
colour register shows as a slightly different RGB (up to 16 levels per channel; 3 levels of
grayscale for the shields' colour). An agent sees ALE's colours, so unmapped AGC screens differ
from the agent's view in every pixel of those colours: a discriminator can tell people from
agents by that alone, a judge could too, and no AGC screen can match the emulator's in the
import's replay check. :class:`PaletteMap` maps each pixel of a javatari colour to the ALE
colour of the same register; ALE's own colours pass unchanged, and any other colour is kept
and counted (``unknown``), so the episode's attributes say how much of it was mapped.

Only the eight registers Space Invaders writes are needed (a test plays the ROM in ale-py and
checks that it draws these and only these, in exactly these ALE colours).
"""

from __future__ import annotations

import numpy as np

#: TIA colour register -> ALE's RGB (ale-py 0.12 NTSC palette) for the colours Space Invaders
#: draws: background, score, shields' and aliens' hues, the ship, the ground.
ALE_RGB: dict[int, tuple[int, int, int]] = {
    0x00: (0, 0, 0),
    0x06: (142, 142, 142),
    0x14: (134, 134, 29),
    0x34: (181, 83, 40),
    0x52: (151, 25, 122),
    0xC4: (50, 132, 50),
    0xE2: (80, 89, 22),
    0xF6: (162, 134, 56),
}

#: The same registers in javatari.js's NTSC table (as the AGC's own build ships it: register r
#: is entry r // 2). Its words are 0xBBGGRR: javatari writes them into a canvas's little-endian
#: RGBA buffer, where they show as R = word & 0xFF, G = (word >> 8) & 0xFF, B = word >> 16.
JAVATARI_WORDS: dict[int, int] = {
    0x00: 0x000000,
    0x06: 0x909090,
    0x14: 0x248484,
    0x34: 0x3050AC,
    0x52: 0x74208C,
    0xC4: 0x407C40,
    0xE2: 0x1C504C,
    0xF6: 0x4484A0,
}


def javatari_rgb(register: int) -> tuple[int, int, int]:
    """The RGB that javatari.js shows (and an AGC screenshot holds) for a colour register."""
    word = JAVATARI_WORDS[register]
    return word & 0xFF, (word >> 8) & 0xFF, word >> 16


def _key(rgb: np.ndarray) -> np.ndarray:
    c = rgb.astype(np.uint32)
    return (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]


class PaletteMap:
    """javatari colours -> ALE colours, pixel by pixel, counting what it did.

    Call it on uint8 RGB screens ``(210, 160, 3)``; it returns a mapped copy. ``pixels``,
    ``mapped`` (pixels whose colour changed) and ``unknown`` (pixels in neither palette, kept
    as they are) accumulate over the calls."""

    def __init__(self) -> None:
        table: dict[int, tuple[int, int, int]] = {}
        for register, ale in ALE_RGB.items():
            table[int(_key(np.array(ale)))] = ale  # ALE's own colours pass unchanged
            table[int(_key(np.array(javatari_rgb(register))))] = ale
        keys = np.array(sorted(table), dtype=np.uint32)
        self._keys = keys
        self._values = np.array([table[int(k)] for k in keys], dtype=np.uint8)
        self.pixels = self.mapped = self.unknown = 0

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        key = _key(rgb)
        pos = np.minimum(np.searchsorted(self._keys, key), len(self._keys) - 1)
        known = self._keys[pos] == key
        out = rgb.copy()
        out[known] = self._values[pos[known]]
        self.pixels += key.size
        self.unknown += int(key.size - known.sum())
        self.mapped += int(np.any(out != rgb, axis=-1).sum())
        return out

    def attrs(self) -> dict[str, object]:
        """The episode attributes that say what was mapped."""
        return {
            "palette": "javatari.js NTSC mapped to ALE NTSC",
            "palette_mapped_share": self.mapped / self.pixels if self.pixels else 0.0,
            "palette_unknown_pixels": self.unknown,
        }
