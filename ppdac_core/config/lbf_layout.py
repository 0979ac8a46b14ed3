"""Which level-based-foraging settings can be laid out: integer combinatorics, no environment code.

Both LBF backends (the native env and the lbforaging package) place players
anywhere, then each food on an inner cell (not on the border) that holds no
player and has no food among its 8 neighbours or 2 cells away in a straight
line. `LBFEnvConfig` asks this module, when it is built, whether every food can
ever fit and whether an unlucky layout can leave no room for the last ones.
"""

from __future__ import annotations

from functools import cache

SEARCH_BUDGET = 200_000
"""Most packings one search examines before giving up."""


def layout_problem(size: int, players: int, foods: int) -> str | None:
    """Why no episode of the setting can start with all its players and foods, or None if some can."""
    if players + foods > size * size:
        return f"more players and foods than the {size * size} cells"
    if _roomy(size, players, foods):
        return None
    most = max_foods(size - 2, foods)
    if most < foods:
        return (
            f"at most {most} foods fit on a {size}x{size} grid (inner cells only, no two foods adjacent "
            "or 2 apart in a line); use a larger size or fewer foods"
        )
    return None


def may_start_short(size: int, players: int, foods: int) -> bool:
    """Whether some placement of the first foods leaves no free inner cell for the next one
    (the spawn then starts the episode with fewer foods)."""
    return not _roomy(size, players, foods) and _may_jam(size - 2, players, foods)


def _roomy(size: int, players: int, foods: int) -> bool:
    """Foods 3 cells apart fit and no placement can jam, so the searches (slow on a large grid) are not needed."""
    inner = size - 2
    return foods <= ((inner + 2) // 3) ** 2 and inner * inner - 13 * (foods - 1) > players


@cache
def _blocks(inner: int) -> tuple[int, ...]:
    """For each inner cell, the bitmask of inner cells a food there rules out (itself included)."""
    masks = []
    for r in range(inner):
        for c in range(inner):
            m = 0
            for dr in range(-2, 3):
                for dc in range(-2, 3):
                    near = max(abs(dr), abs(dc)) <= 1 or (dr == 0 or dc == 0)
                    rr, cc = r + dr, c + dc
                    if near and 0 <= rr < inner and 0 <= cc < inner:
                        m |= 1 << (rr * inner + cc)
            masks.append(m)
    return tuple(masks)


@cache
def max_foods(inner: int, wanted: int) -> int:
    """min(wanted, the most foods the spacing rule fits on an inner x inner area).

    Branch and bound over the lowest free cell (food there or not); if the search
    budget runs out first, `wanted` is assumed to fit (only proven misfits are errors).
    """
    if inner <= 0:
        return 0
    if wanted <= ((inner + 2) // 3) ** 2:
        return wanted  # foods on every third row and column fit
    wanted = min(wanted, ((inner + 1) // 2) ** 2)  # at most one food per 2x2 block
    blocks = _blocks(inner)
    budget = [SEARCH_BUDGET]
    best = [0]

    def place(free: int, count: int) -> None:
        if count > best[0]:
            best[0] = count
        if best[0] >= wanted or count + free.bit_count() <= best[0]:
            return
        budget[0] -= 1
        if budget[0] < 0:
            best[0] = wanted
            return
        cell = (free & -free).bit_length() - 1
        place(free & ~blocks[cell], count + 1)
        place(free & ~(1 << cell), count)

    place((1 << (inner * inner)) - 1, 0)
    return best[0]


@cache
def _may_jam(inner: int, players: int, foods: int) -> bool:
    """Whether some placement of fewer than `foods` foods leaves no more free inner cells than players."""
    blocks = _blocks(inner)
    budget = [SEARCH_BUDGET]

    def jam(free: int, start: int, placed: int) -> bool:
        n_free = free.bit_count()
        if n_free <= players:
            return True
        left = foods - 1 - placed
        if left == 0 or n_free - 13 * left > players:
            return False
        budget[0] -= 1
        if budget[0] < 0:
            return True  # could not rule it out
        rest = free >> start
        cell = start
        while rest:
            if rest & 1 and jam(free & ~blocks[cell], cell + 1, placed + 1):
                return True
            rest >>= 1
            cell += 1
        return False

    return jam((1 << (inner * inner)) - 1, 0, 0)
