"""Per-direction packet counters: the sender's counter and the receiver's replay window.

Counter rules (both directions, both sides)
-------------------------------------------
* A counter is an unsigned 64-bit integer. ``0`` is never sent and never
  accepted: it means "nothing yet".
* A sender's counter strictly increases and never wraps. ``2**64 - 1`` is the
  last counter a sender may use; :meth:`SendCounter.next` raises
  :class:`OverflowError` rather than wrap. After it, the receiver accepts nothing
  newer (there is nothing newer), only unseen counters still inside its window.
* **Counter epoch.** A restarted sender must still be newer than everything it
  sent before, or its peer's replay window would drop it. The high 32 bits of
  the counter are an *epoch* passed in by the caller and the low 32 bits count
  packets from 1, so the first counter of a process is ``(epoch << 32) + 1``.
  The caller passes a value that grows across restarts: wall-clock seconds at
  start are right if the clock is trustworthy (valid until 2106); a board
  without a real-time clock must persist a boot counter instead. More than
  2**32 packets carry into the epoch bits, which stays monotonic and is still
  overtaken by the next restart's epoch as long as the sender sends fewer than
  2**32 packets per second of wall clock.

The rule "a control sequence is applied only if newer than the last one
applied" is the compensator's, not this window's: the window only refuses
exact repeats and counters that fell out of it.
"""

from __future__ import annotations

from common.defaults import REPLAY_WINDOW

#: Largest counter (the last one a sender may use).
COUNTER_MAX = (1 << 64) - 1
#: Bits of the counter below the epoch.
EPOCH_SHIFT = 32
#: Largest epoch.
EPOCH_MAX = (1 << (64 - EPOCH_SHIFT)) - 1

_WORD_BITS = 64


class ReplayWindow:
    """Sliding replay window over 64-bit counters, RFC 6479 style.

    A counter ``c`` is accepted once, if ``0 < c`` and ``top - c < width``, where
    ``top`` is the highest counter accepted so far. The bitmap is a ring of
    64-bit words; moving ``top`` forward clears at most the whole ring once, so
    both operations are O(1) amortised and allocate nothing beyond small ints.

    Parameters
    ----------
    width
        How many counters, ending at ``top``, are remembered.
    """

    __slots__ = ("_nwords", "_top", "_width", "_words")

    def __init__(self, width: int = REPLAY_WINDOW) -> None:
        if width < 1:
            raise ValueError(f"replay window width must be >= 1, got {width}")
        self._width = width
        # ``width`` consecutive counters span at most ceil(width / 64) + 1 words,
        # so a ring of that many words never clears a word still in the window.
        self._nwords = -(-width // _WORD_BITS) + 1
        self._words = [0] * self._nwords
        self._top = 0

    @property
    def width(self) -> int:
        """How many counters the window remembers."""
        return self._width

    @property
    def top(self) -> int:
        """Highest counter accepted so far (0 if none)."""
        return self._top

    def check(self, counter: int) -> bool:
        """Whether ``counter`` would be accepted. Changes nothing.

        Raises
        ------
        ValueError
            If ``counter`` is not a 64-bit unsigned value (the codec never
            produces one, so this is a bug on our side).
        """
        if counter > self._top:
            if counter > COUNTER_MAX:
                raise ValueError(f"counter {counter} exceeds 64 bits")
            return True
        if counter <= 0 or self._top - counter >= self._width:
            if counter < 0:
                raise ValueError(f"counter {counter} is negative")
            return False
        return not self._words[(counter >> 6) % self._nwords] >> (counter & 63) & 1

    def accept(self, counter: int) -> bool:
        """Check ``counter`` and, if it passes, record it.

        Call only after the packet authenticated, or a forged counter would
        slide the window past the real sender.

        Returns
        -------
        bool
            True if the counter was new and is now recorded.

        Raises
        ------
        ValueError
            As :meth:`check`.
        """
        top = self._top
        words = self._words
        nwords = self._nwords
        if counter > top:
            if counter > COUNTER_MAX:
                raise ValueError(f"counter {counter} exceeds 64 bits")
            old_word = top >> 6
            new_word = counter >> 6
            if new_word - old_word >= nwords:
                for i in range(nwords):
                    words[i] = 0
            else:
                for w in range(old_word + 1, new_word + 1):
                    words[w % nwords] = 0
            self._top = counter
        elif counter <= 0 or top - counter >= self._width:
            if counter < 0:
                raise ValueError(f"counter {counter} is negative")
            return False
        index = (counter >> 6) % nwords
        bit = 1 << (counter & 63)
        word = words[index]
        if word & bit:
            return False
        words[index] = word | bit
        return True


class SendCounter:
    """A sender's strictly increasing 64-bit counter with a restart epoch.

    Parameters
    ----------
    epoch
        High 32 bits of every counter; must grow across restarts of the
        sender (see the module notes).
    """

    __slots__ = ("_last",)

    def __init__(self, epoch: int) -> None:
        if not 0 <= epoch <= EPOCH_MAX:
            raise ValueError(f"counter epoch {epoch} outside 0..{EPOCH_MAX}")
        self._last = epoch << EPOCH_SHIFT

    @property
    def last(self) -> int:
        """The counter handed out last (``epoch << 32`` before the first)."""
        return self._last

    def next(self) -> int:
        """Return the next counter.

        Raises
        ------
        OverflowError
            After :data:`COUNTER_MAX`: the sender must restart with a newer
            epoch rather than wrap.
        """
        if self._last >= COUNTER_MAX:
            raise OverflowError("64-bit packet counter exhausted; restart with a newer epoch")
        self._last += 1
        return self._last
