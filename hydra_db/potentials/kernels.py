"""Numba kernels of the soft-disk potential (Moakler & Newhall, Eq. 2).

Pair law, r = |x_i - x_j| (minimum image in a periodic box), sigma = R_i + R_j:

    phi(r) = epsilon * (1 - r/sigma)**alpha        for r < sigma, else 0
    phi'(r) = -epsilon * alpha / sigma * (1 - r/sigma)**(alpha-1)
    phi''(r) = epsilon * alpha * (alpha-1) / sigma**2 * (1 - r/sigma)**(alpha-2)

Wall law (walled boxes), D = distance of a disk centre from a wall at 0 or L on each axis:

    epsilon * (1 - D/R_i)**alpha                    for D < R_i

The wall law is continued smoothly for D < 0 (centre beyond the wall), so a descent that overshoots is
pushed back rather than meeting a discontinuity.

Arrays: images ``X`` are ``(m, n*dim)`` rows of flat positions ``[x0, y0, x1, y1, ...]``; ``radii`` is
``(n,)``; ``box`` is ``(dim,)``. Every kernel fills caller-owned outputs in place. ``periodic`` and the
neighbour method are plain arguments, so one compiled kernel serves every system.

Neighbour search (``method`` in the kernel args): ``_energy_gradient_all_pairs`` loops over all n(n-1)/2 pairs
(fastest for small n). ``_energy_gradient_cells`` bins each image into cells (side >= the largest sigma) by a
counting sort, copies positions and radii into cell order, and visits each cell's own pairs plus a half shell of
neighbour cells from a table built once per potential (``neighbour_cell_table``), so each pair is seen once and
the cost is O(n). ``_energy_gradient_verlet`` keeps a Verlet list per batch row between calls (see the section
"Verlet lists" below) and is bitwise equal to all pairs. A periodic cell grid needs at least 3 cells per side
(else a neighbour cell would be visited twice); below that the grid is a single cell, which is all pairs.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _min_image(d, side, inv_side):
    # nearest image of any coordinate difference; floor(t + 0.5) is rint without banker's rounding
    return d - side * math.floor(d * inv_side + 0.5)


@numba.njit(cache=True, inline="always")
def _near_image(d, side, half, periodic):
    # nearest image of a difference of two *wrapped* coordinates (|d| < side): one conditional shift,
    # much cheaper than floor() in the pair loop. Identity for walled boxes.
    if periodic:
        if d > half:
            return d - side
        if d < -half:
            return d + side
    return d


@numba.njit(cache=True, inline="always")
def _pair_law(r2, sigma, alpha, epsilon):
    """(phi(r), phi'(r)/r) of a pair in contact, r2 = r**2 < sigma**2.

    Scalar-only on purpose: numba helpers that take arrays pay reference counting per call, which made
    the pair loop ten times slower."""
    r = math.sqrt(r2)
    overlap = 1.0 - r / sigma
    if r == 0.0:  # coincident centres: the force direction is undefined; check_positions rejects them
        return epsilon * overlap**alpha, 0.0
    if alpha == 2.0:
        return epsilon * overlap * overlap, -2.0 * epsilon * overlap / (sigma * r)
    return epsilon * overlap**alpha, -alpha * epsilon * overlap ** (alpha - 1.0) / (sigma * r)


@numba.njit(cache=True)
def _wrap_into(x, w, box, periodic):
    """w = x mapped into [0, L) per axis (a copy for walled boxes): pair differences of w lie in (-L, L)."""
    dim = box.shape[0]
    if not periodic:
        w[:] = x
        return
    for i in range(x.shape[0] // dim):
        for a in range(dim):
            q = x[i * dim + a]
            side = box[a]
            # most coordinates are inside already: skip the division and floor (a quarter of a Verlet call)
            w[i * dim + a] = q if 0.0 <= q < side else q - side * math.floor(q / side)


@numba.njit(cache=True)
def _wall_energy_gradient(x, g, radii, box, alpha, epsilon):
    """Add every disk's wall terms into g (flat); return their energy."""
    dim = box.shape[0]
    e_total = 0.0
    for i in range(radii.shape[0]):
        R = radii[i]
        for a in range(dim):
            q = x[i * dim + a]
            for wall in range(2):
                # distance to the wall at 0 is q (dD/dq = +1); to the wall at L it is L - q (dD/dq = -1)
                D = q if wall == 0 else box[a] - q
                if D < R:
                    overlap = 1.0 - D / R
                    e_total += epsilon * overlap**alpha
                    dphi = -alpha * epsilon * overlap ** (alpha - 1.0) / R
                    g[i * dim + a] += dphi if wall == 0 else -dphi
    return e_total


@numba.njit(cache=True, inline="always")
def _add_own(g, i, dim, gx, gy, gz):
    """g[i] += particle i's own pair sums, kept in registers over its row of partners. The all-pairs and Verlet
    loops share this order (pairs (i, j > i) lexicographic), so their results agree bit for bit."""
    g[i * dim] += gx
    g[i * dim + 1] += gy
    if dim == 3:
        g[i * dim + 2] += gz


@numba.njit(cache=True)
def _finish(x, g, radii, box, walls, alpha, epsilon, free_mask, e):
    """Add the walls, zero the pinned DOF and return the total energy of one image."""
    if walls:
        e += _wall_energy_gradient(x, g, radii, box, alpha, epsilon)
    for q in range(g.shape[0]):
        if not free_mask[q]:
            g[q] = 0.0
    return e


@numba.njit(cache=True)
def _energy_gradient_all_pairs(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, w):
    if box.shape[0] == 2:
        _all_pairs_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, 2, w)
    else:
        _all_pairs_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, 3, w)


@numba.njit(cache=True, inline="always")
def _all_pairs_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, dim, w):
    """Fill E (m,) and G (m, ndof) by a double loop over all pairs.

    The pair body is repeated in _cells_row and _verlet_body on purpose: running all pairs through the cell kernel
    (one cell) costs 20% at n = 24 (1.26 vs 1.03 us), and a helper taking the arrays costs 10x (reference
    counting per call). _verlet_body keeps this loop's order of operations exactly (bitwise-equal results)."""
    n = radii.shape[0]
    three = dim == 3
    Lx, Ly = box[0], box[1]
    Lz = box[2] if three else 1.0
    hx, hy, hz = 0.5 * Lx, 0.5 * Ly, 0.5 * Lz
    for k in range(X.shape[0]):
        g = G[k]
        g[:] = 0.0
        e = 0.0
        _wrap_into(X[k], w, box, periodic)
        for i in range(n - 1):
            xi, yi = w[i * dim], w[i * dim + 1]
            zi = w[i * dim + 2] if three else 0.0
            Ri = radii[i]
            gxi, gyi, gzi = 0.0, 0.0, 0.0
            for j in range(i + 1, n):
                dx = _near_image(xi - w[j * dim], Lx, hx, periodic)
                dy = _near_image(yi - w[j * dim + 1], Ly, hy, periodic)
                dz = _near_image(zi - w[j * dim + 2], Lz, hz, periodic) if three else 0.0
                sigma = Ri + radii[j]
                r2 = dx * dx + dy * dy + dz * dz
                if r2 < sigma * sigma:
                    pe, c = _pair_law(r2, sigma, alpha, epsilon)
                    e += pe
                    gxi += c * dx
                    gyi += c * dy
                    g[j * dim] -= c * dx
                    g[j * dim + 1] -= c * dy
                    if three:
                        gzi += c * dz
                        g[j * dim + 2] -= c * dz
            _add_own(g, i, dim, gxi, gyi, gzi)
        E[k] = _finish(X[k], g, radii, box, walls, alpha, epsilon, free_mask, e)


def half_shell_offsets(dim: int) -> np.ndarray:
    """Cell offsets in {-1,0,1}^dim that are lexicographically positive: with the cell itself, each
    neighbouring pair of cells is visited exactly once. Shape (3**dim // 2, dim)."""
    grid = np.array(np.meshgrid(*([[-1, 0, 1]] * dim), indexing="ij")).reshape(dim, -1).T
    positive = [o for o in grid if tuple(o) > (0,) * dim]
    return np.array(positive, dtype=np.int64)


def row_major_strides(n_cells: np.ndarray) -> np.ndarray:
    """Flat cell index = sum(cell[a] * strides[a]) over the grid ``n_cells`` (last axis fastest)."""
    n_cells = np.asarray(n_cells, dtype=np.int64)
    return np.array([int(np.prod(n_cells[a + 1:])) for a in range(n_cells.size)], dtype=np.int64)


def neighbour_cell_table(n_cells: np.ndarray, periodic: bool) -> np.ndarray:
    """(cells, 3**dim // 2) flat indices of each cell's half-shell neighbours (half_shell_offsets), -1 where a
    neighbour lies outside a walled box. Built once per potential, so the pair loops never convert between flat
    and integer cell coordinates. A single cell has no neighbours (shape (1, 0)): the search is all pairs."""
    n_cells = np.asarray(n_cells, dtype=np.int64)
    dim = n_cells.size
    if int(np.prod(n_cells)) == 1:
        return np.empty((1, 0), dtype=np.int64)
    coords = np.array(np.unravel_index(np.arange(int(np.prod(n_cells))), tuple(n_cells))).T  # row-major
    shifted = coords[:, None, :] + half_shell_offsets(dim)[None, :, :]
    outside = np.any((shifted < 0) | (shifted >= n_cells), axis=2)
    flat = np.ravel_multi_index(tuple(shifted[..., a] for a in range(dim)), tuple(n_cells), mode="wrap")
    if not periodic:
        flat[outside] = -1
    return np.ascontiguousarray(flat, dtype=np.int64)


@numba.njit(cache=True)
def _bin_into_cells(w, dim, box, n_cells, strides, cell_of, start, order):
    """Counting sort of the particles by cell: afterwards cell c holds particles order[start[c]:start[c+1]], in
    ascending index. ``w``: positions wrapped into the box (periodic) or as they are (walls: centres beyond a
    wall go to the edge cell, which keeps every contact within adjacent cells)."""
    n = cell_of.shape[0]
    total = start.shape[0] - 1
    start[:] = 0
    for i in range(n):
        flat = 0
        for a in range(dim):
            c = int(w[i * dim + a] / box[a] * n_cells[a])
            if c < 0:
                c = 0
            elif c >= n_cells[a]:
                c = n_cells[a] - 1
            flat += c * strides[a]
        cell_of[i] = flat
        start[flat + 1] += 1
    for c in range(total):
        start[c + 1] += start[c]
    # place each particle at its cell's cursor; the cursors end at the next cell's start, so shift them back
    for i in range(n):
        p = start[cell_of[i]]
        order[p] = i
        start[cell_of[i]] = p + 1
    for c in range(total, 0, -1):
        start[c] = start[c - 1]
    start[0] = 0


@numba.njit(cache=True, inline="always")
def _pair_r2(x, i, j, box, periodic, dim):
    """|x_i - x_j|^2, minimum image where periodic."""
    r2 = 0.0
    for a in range(dim):
        d = x[i * dim + a] - x[j * dim + a]
        if periodic:
            d = _min_image(d, box[a], 1.0 / box[a])
        r2 += d * d
    return r2


@numba.njit(cache=True)
def _pairs_within(x, w, radii, box, periodic, n_cells, strides, table, extra, cell_of, start, order, out_i, out_j):
    """Pairs i < j with r_ij < sigma_ij + extra (minimum image, distances from ``x``; ``w`` is x wrapped, for the
    binning), found through the cell grid, written unsorted to out_i / out_j. Returns their count, or -1 when
    more than out_i.shape[0] were found. Cell side >= max sigma + extra."""
    dim = box.shape[0]
    _bin_into_cells(w, dim, box, n_cells, strides, cell_of, start, order)
    cap = out_i.shape[0]
    count = 0
    for c in range(table.shape[0]):
        s0 = start[c]
        s1 = start[c + 1]
        if s0 == s1:
            continue
        # o = -1: pairs inside this cell; o >= 0: pairs with one cell of the half shell
        for o in range(-1, table.shape[1]):
            other = c if o < 0 else table[c, o]
            if other < 0:
                continue
            for p in range(s0, s1):
                i = order[p]
                for q in range(p + 1 if o < 0 else start[other], start[other + 1]):
                    j = order[q]
                    reach = radii[i] + radii[j] + extra
                    if _pair_r2(x, i, j, box, periodic, dim) < reach * reach:
                        if count == cap:
                            return -1
                        out_i[count] = min(i, j)
                        out_j[count] = max(i, j)
                        count += 1
    return count


@numba.njit(cache=True, inline="always")
def _cells_row(w, g, radii, box, periodic, alpha, epsilon, n_cells, strides, table, cells, dim):
    """Pair energy of one wrapped image ``w``; its pair gradient into ``g`` (zeroed here). The particles are
    binned by a counting sort and copied in cell order (ws, rs, gs), so the pair loop streams contiguous memory;
    the gradient is scattered back to particle order at the end."""
    cell_of, start, order, ws, rs, gs = cells
    three = dim == 3
    Lx, Ly = box[0], box[1]
    Lz = box[2] if three else 1.0
    hx, hy, hz = 0.5 * Lx, 0.5 * Ly, 0.5 * Lz
    _bin_into_cells(w, dim, box, n_cells, strides, cell_of, start, order)
    n = order.shape[0]
    for p in range(n):
        i = order[p]
        rs[p] = radii[i]
        for a in range(dim):
            ws[p * dim + a] = w[i * dim + a]
    gs[:] = 0.0
    e = 0.0
    for c in range(table.shape[0]):
        s0 = start[c]
        s1 = start[c + 1]
        if s0 == s1:
            continue
        for o in range(-1, table.shape[1]):
            other = c if o < 0 else table[c, o]
            if other < 0:
                continue
            t1 = start[other + 1]
            for p in range(s0, s1):
                xi, yi = ws[p * dim], ws[p * dim + 1]
                zi = ws[p * dim + 2] if three else 0.0
                Ri = rs[p]
                gxi, gyi, gzi = 0.0, 0.0, 0.0
                for q in range(p + 1 if o < 0 else start[other], t1):
                    dx = _near_image(xi - ws[q * dim], Lx, hx, periodic)
                    dy = _near_image(yi - ws[q * dim + 1], Ly, hy, periodic)
                    dz = _near_image(zi - ws[q * dim + 2], Lz, hz, periodic) if three else 0.0
                    sigma = Ri + rs[q]
                    r2 = dx * dx + dy * dy + dz * dz
                    if r2 < sigma * sigma:
                        pe, cf = _pair_law(r2, sigma, alpha, epsilon)
                        e += pe
                        gxi += cf * dx
                        gyi += cf * dy
                        gs[q * dim] -= cf * dx
                        gs[q * dim + 1] -= cf * dy
                        if three:
                            gzi += cf * dz
                            gs[q * dim + 2] -= cf * dz
                _add_own(gs, p, dim, gxi, gyi, gzi)
    for p in range(n):
        i = order[p]
        for a in range(dim):
            g[i * dim + a] = gs[p * dim + a]
    return e


@numba.njit(cache=True)
def _energy_gradient_cells(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides, table,
                           w, cells):
    """Fill E and G through a cell list rebuilt for each image. Cell side >= max sigma."""
    if box.shape[0] == 2:
        _cells_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides, table, w,
                    cells, 2)
    else:
        _cells_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides, table, w,
                    cells, 3)


@numba.njit(cache=True, inline="always")
def _cells_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides, table, w, cells,
                dim):
    for k in range(X.shape[0]):
        _wrap_into(X[k], w, box, periodic)
        e = _cells_row(w, G[k], radii, box, periodic, alpha, epsilon, n_cells, strides, table, cells, dim)
        E[k] = _finish(X[k], G[k], radii, box, walls, alpha, epsilon, free_mask, e)


@numba.njit(cache=True)
def _contacts_cells(x, radii, box, periodic, n_cells, strides, table):
    """(k, 2) contact pairs (i < j, r < sigma), unsorted, through the cell grid (one cell: all pairs). Not a hot
    path: allocates its own work arrays."""
    n = radii.shape[0]
    if table.shape[0] == 1:
        return _contacts_all_pairs(x, radii, box, periodic)
    w = np.empty(x.shape[0])
    _wrap_into(x, w, box, periodic)
    cell_of = np.empty(n, dtype=np.int64)
    start = np.empty(table.shape[0] + 1, dtype=np.int64)
    order = np.empty(n, dtype=np.int64)
    cap = 4 * n + 16
    count = -1
    while count < 0:  # bounded: once cap >= n(n-1)/2 every pair fits
        cap = min(cap, n * (n - 1) // 2 + 1)
        pairs_i = np.empty(cap, dtype=np.int64)
        pairs_j = np.empty(cap, dtype=np.int64)
        count = _pairs_within(x, w, radii, box, periodic, n_cells, strides, table, 0.0, cell_of, start, order,
                              pairs_i, pairs_j)
        cap *= 2
    pairs = np.empty((count, 2), dtype=np.int64)
    pairs[:, 0] = pairs_i[:count]
    pairs[:, 1] = pairs_j[:count]
    return pairs


@numba.njit(cache=True)
def _first_coincident(x, pairs, radii, box, periodic, rel):
    """Row of the first pair in ``pairs`` whose centres are closer than ``rel`` sigma_ij (minimum image), or -1."""
    dim = box.shape[0]
    for p in range(pairs.shape[0]):
        i, j = pairs[p, 0], pairs[p, 1]
        r2 = 0.0
        for a in range(dim):
            d = x[i * dim + a] - x[j * dim + a]
            if periodic:
                d -= box[a] * np.floor(d / box[a] + 0.5)
            r2 += d * d
        if math.sqrt(r2) < rel * (radii[i] + radii[j]):
            return p
    return -1


@numba.njit(cache=True)
def _contacts_all_pairs(x, radii, box, periodic):
    """_contacts_cells on a one-cell grid (small systems): the same pairs in the same (lexicographic) order, the
    same arithmetic as _pairs_within, without binning or its work arrays (half the call on paper24)."""
    n = radii.shape[0]
    dim = box.shape[0]
    cap = 4 * n + 16
    while True:  # bounded: once cap >= n(n-1)/2 every pair fits
        cap = min(cap, n * (n - 1) // 2 + 1)
        pairs = np.empty((cap, 2), dtype=np.int64)
        count = 0
        for i in range(n):
            for j in range(i + 1, n):
                reach = radii[i] + radii[j]
                if _pair_r2(x, i, j, box, periodic, dim) < reach * reach:
                    if count < cap:
                        pairs[count, 0] = i
                        pairs[count, 1] = j
                    count += 1
        if count <= cap:
            return pairs[:count].copy()
        cap = count


@numba.njit(cache=True)
def _sorted_pairs(pairs, n):
    """The pairs (i < j, each once) in lexicographic order: as given when they already are (the all-pairs search
    finds them so), else sorted by the key i * n + j (distinct per pair, so the order is np.lexsort's)."""
    for p in range(1, pairs.shape[0]):
        if pairs[p - 1, 0] * n + pairs[p - 1, 1] > pairs[p, 0] * n + pairs[p, 1]:
            return pairs[np.argsort(pairs[:, 0] * n + pairs[:, 1])]
    return pairs


# -- Verlet lists -------------------------------------------------------------------------------------------
# One list per row of the kernel's X (slot = row % slots), kept between calls: the rows of a string move little
# between calls (RKL stages, steps). A row's list holds every pair with r < sigma_ij + skin at its reference
# positions; while no particle has moved more than skin/2 from them (minimum image) no pair outside the list can
# be in contact, so the list is reused; otherwise it is rebuilt through the cell grid (cell side >= max sigma +
# skin). Each list is stored by first index (CSR, i < j, j ascending), so the pair loop visits the contacts in
# exactly the order of the all-pairs loop: the result is the all-pairs result bit for bit, whatever the history
# of the list (a row's energy never depends on which calls came before).
# Shared state: the lists live in the potential's scratch, so two kernels of one potential must not run at once
# (the engine runs one kernel per potential at a time; a process pool gives each process its own potential).


@numba.njit(cache=True)
def _within_skin(w, ref, box, periodic, half_skin, dim):
    """True if no particle of the wrapped image w is farther than half_skin from ref (minimum image)."""
    limit2 = half_skin * half_skin
    for i in range(w.shape[0] // dim):
        d2 = 0.0
        for a in range(dim):
            d = _near_image(w[i * dim + a] - ref[i * dim + a], box[a], 0.5 * box[a], periodic)
            d2 += d * d
        if d2 > limit2:
            return False
    return True


@numba.njit(cache=True)
def _build_verlet_row(w, radii, box, periodic, n_cells, strides, table, skin, cells, verlet, slot):
    """Rebuild slot's list from the wrapped image w. False (slot left invalid) if the pairs overflow its capacity."""
    cell_of, start, order = cells[0], cells[1], cells[2]
    ref, nb_start, nb_j, valid, pair_i, pair_j, stats = verlet
    valid[slot] = 0
    stats[0] += 1
    count = _pairs_within(w, w, radii, box, periodic, n_cells, strides, table, skin, cell_of, start, order, pair_i,
                          pair_j)
    if count < 0:
        stats[2] += 1
        return False
    ns = nb_start[slot]
    nb = nb_j[slot]
    ns[:] = 0
    for p in range(count):
        ns[pair_i[p] + 1] += 1
    for i in range(ns.shape[0] - 1):
        ns[i + 1] += ns[i]
    for p in range(count):  # cursors, shifted back below (as in _bin_into_cells)
        i = pair_i[p]
        nb[ns[i]] = pair_j[p]
        ns[i] += 1
    for i in range(ns.shape[0] - 1, 0, -1):
        ns[i] = ns[i - 1]
    ns[0] = 0
    for i in range(ns.shape[0] - 1):  # insertion sort of each (short) row: j ascending
        for p in range(ns[i] + 1, ns[i + 1]):
            v = nb[p]
            q = p - 1
            while q >= ns[i] and nb[q] > v:
                nb[q + 1] = nb[q]
                q -= 1
            nb[q + 1] = v
    ref[slot, :] = w
    valid[slot] = 1
    return True


@numba.njit(cache=True)
def _energy_gradient_verlet(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides, table,
                            skin, w, cells, verlet):
    if box.shape[0] == 2:
        _verlet_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides, table, skin,
                     w, cells, verlet, 2)
    else:
        _verlet_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides, table, skin,
                     w, cells, verlet, 3)


@numba.njit(cache=True, inline="always")
def _verlet_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides, table, skin, w,
                 cells, verlet, dim):
    n = radii.shape[0]
    three = dim == 3
    Lx, Ly = box[0], box[1]
    Lz = box[2] if three else 1.0
    hx, hy, hz = 0.5 * Lx, 0.5 * Ly, 0.5 * Lz
    ref, nb_start, nb_j, valid, stats = verlet[0], verlet[1], verlet[2], verlet[3], verlet[6]
    slots = valid.shape[0]
    for k in range(X.shape[0]):
        g = G[k]
        slot = k % slots
        _wrap_into(X[k], w, box, periodic)
        stats[1] += 1
        if not (valid[slot] and _within_skin(w, ref[slot], box, periodic, 0.5 * skin, dim)):
            if not _build_verlet_row(w, radii, box, periodic, n_cells, strides, table, skin, cells, verlet, slot):
                # more pairs than the list holds (a far too dense configuration): this row through the cells
                e = _cells_row(w, g, radii, box, periodic, alpha, epsilon, n_cells, strides, table, cells, dim)
                E[k] = _finish(X[k], g, radii, box, walls, alpha, epsilon, free_mask, e)
                continue
        ns = nb_start[slot]
        nb = nb_j[slot]
        g[:] = 0.0
        e = 0.0
        for i in range(n):
            xi, yi = w[i * dim], w[i * dim + 1]
            zi = w[i * dim + 2] if three else 0.0
            Ri = radii[i]
            gxi, gyi, gzi = 0.0, 0.0, 0.0
            for p in range(ns[i], ns[i + 1]):
                j = nb[p]
                dx = _near_image(xi - w[j * dim], Lx, hx, periodic)
                dy = _near_image(yi - w[j * dim + 1], Ly, hy, periodic)
                dz = _near_image(zi - w[j * dim + 2], Lz, hz, periodic) if three else 0.0
                sigma = Ri + radii[j]
                r2 = dx * dx + dy * dy + dz * dz
                if r2 < sigma * sigma:
                    pe, c = _pair_law(r2, sigma, alpha, epsilon)
                    e += pe
                    gxi += c * dx
                    gyi += c * dy
                    g[j * dim] -= c * dx
                    g[j * dim + 1] -= c * dy
                    if three:
                        gzi += c * dz
                        g[j * dim + 2] -= c * dz
            _add_own(g, i, dim, gxi, gyi, gzi)
        E[k] = _finish(X[k], g, radii, box, walls, alpha, epsilon, free_mask, e)


@numba.njit(cache=True)
def _dense_from_coo(rows, cols, vals, n):
    """The (n, n) matrix of COO triplets (duplicates summed): the dense Hessian is the sparse one's entries."""
    H = np.zeros((n, n))
    for k in range(rows.shape[0]):
        H[rows[k], cols[k]] += vals[k]
    return H


@numba.njit(cache=True)
def _wall_contacts(x, radii, box):
    """(k, 3) rows (particle, axis, side) with side 0 for the wall at 0 and 1 for the wall at L."""
    n = radii.shape[0]
    dim = box.shape[0]
    out = np.empty((2 * n * dim, 3), dtype=np.int64)
    count = 0
    for i in range(n):
        for a in range(dim):
            q = x[i * dim + a]
            if q < radii[i]:
                out[count, 0] = i
                out[count, 1] = a
                out[count, 2] = 0
                count += 1
            if box[a] - q < radii[i]:
                out[count, 0] = i
                out[count, 1] = a
                out[count, 2] = 1
                count += 1
    return out[:count].copy()


@numba.njit(cache=True)
def _rattlers(n, dim, pairs, wall_particles):
    """Recursive rattler removal: a particle with fewer than dim+1 contacts (pairs + walls) is a rattler;
    removing it lowers its neighbours' counts, which can make them rattlers in turn."""
    count = np.zeros(n, dtype=np.int64)
    for p in range(pairs.shape[0]):
        count[pairs[p, 0]] += 1
        count[pairs[p, 1]] += 1
    for w in range(wall_particles.shape[0]):
        count[wall_particles[w]] += 1
    rattler = np.zeros(n, dtype=np.bool_)
    changed = True
    while changed:
        changed = False
        for i in range(n):
            if not rattler[i] and count[i] < dim + 1:
                rattler[i] = True
                changed = True
                for p in range(pairs.shape[0]):
                    a = pairs[p, 0]
                    b = pairs[p, 1]
                    if a == i and not rattler[b]:
                        count[b] -= 1
                    elif b == i and not rattler[a]:
                        count[a] -= 1
    return rattler


def cell_scratch(n: int, dim: int, cells: int) -> tuple:
    """Work arrays of a cell search, allocated once per potential: cell of each particle, start of each cell
    (cells + 1), particles in cell order, and the positions, radii and gradient in that order."""
    return (np.empty(n, dtype=np.int64), np.empty(cells + 1, dtype=np.int64), np.empty(n, dtype=np.int64),
            np.empty(n * dim), np.empty(n), np.empty(n * dim))


def verlet_state(n: int, dim: int, slots: int, capacity: int) -> tuple:
    """Persistent Verlet lists of ``slots`` rows: reference positions (slots, ndof), CSR starts (slots, n + 1) and
    partners (slots, capacity), a valid flag per slot, two pair buffers for rebuilding (capacity,), and counters
    [lists built, rows evaluated, rows that overflowed to the cell path]."""
    # int32 partners and starts: half the memory traffic of the pair loop (a row's list is streamed once per call)
    return (np.zeros((slots, n * dim)), np.zeros((slots, n + 1), dtype=np.int32),
            np.zeros((slots, capacity), dtype=np.int32), np.zeros(slots, dtype=np.int64),
            np.empty(capacity, dtype=np.int64), np.empty(capacity, dtype=np.int64), np.zeros(3, dtype=np.int64))


ALL_PAIRS, CELLS, VERLET = 0, 1, 2  # the kernel's neighbour method codes


@numba.njit(cache=True)
def soft_disks_kernel(X, E, G, args):
    """The protocol's ``numba_kernel`` entry point: ``args`` is the tuple built by SoftDisks.numba_kernel,
    (radii, box, periodic, walls, alpha, epsilon, free_mask, method, n_cells, strides, table, skin, w, cells,
    verlet): method is ALL_PAIRS, CELLS or VERLET; w (ndof,) the wrapped image; cells (cell_scratch) and verlet
    (verlet_state) the work arrays and lists. Allocates nothing."""
    radii, box, periodic, walls, alpha, epsilon, free_mask, method, n_cells, strides, table, skin, w, cells, verlet = args
    if method == VERLET:
        _energy_gradient_verlet(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides,
                                table, skin, w, cells, verlet)
    elif method == CELLS:
        _energy_gradient_cells(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, strides,
                               table, w, cells)
    else:
        _energy_gradient_all_pairs(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, w)


@numba.njit(cache=True)
def _contact_block(x, i, j, radii, box, inv_box, periodic, alpha, epsilon, u, K):
    """The pair (i, j)'s Hessian block K = phi'' u u^T + phi'/r (I - u u^T) (dim x dim, into K; u: the unit
    vector from j to i), False when they do not overlap (or coincide)."""
    dim = box.shape[0]
    sigma = radii[i] + radii[j]
    r2 = 0.0
    for a in range(dim):
        d = x[i * dim + a] - x[j * dim + a]
        if periodic:
            d = _min_image(d, box[a], inv_box[a])
        u[a] = d
        r2 += d * d
    if r2 >= sigma * sigma or r2 == 0.0:
        return False
    r = math.sqrt(r2)
    for a in range(dim):
        u[a] /= r
    overlap = 1.0 - r / sigma
    dphi = -epsilon * alpha * overlap ** (alpha - 1.0) / sigma
    d2phi = epsilon * alpha * (alpha - 1.0) * overlap ** (alpha - 2.0) / (sigma * sigma)
    for a in range(dim):
        for b in range(dim):
            K[a, b] = (d2phi - dphi / r) * u[a] * u[b]
            if a == b:
                K[a, b] += dphi / r
    return True


@numba.njit(cache=True)
def _wall_curvature(q, R, side, wall, alpha, epsilon):
    """phi'' of a particle of radius R at coordinate q against the wall at 0 (wall 0) or at ``side`` (wall 1);
    0 when it does not touch it."""
    D = q if wall == 0 else side - q
    if D >= R:
        return 0.0
    overlap = 1.0 - D / R
    return epsilon * alpha * (alpha - 1.0) * overlap ** (alpha - 2.0) / (R * R)


@numba.njit(cache=True)
def _hessian_coo(x, pairs, radii, box, periodic, walls, alpha, epsilon, free_pos):
    """The free-DOF Hessian as COO triplets (rows, cols, values; duplicates to be summed), O(pairs) memory.

    ``free_pos[q]`` is the row of DOF q among the free DOF, -1 for a pinned DOF. Each pair gives the blocks +K
    at (i,i), (j,j) and -K at (i,j), (j,i) with K = phi'' u u^T + phi'/r (I - u u^T); each wall overlap adds
    phi'' on its particle's diagonal. The dense Hessian is built from the same triplets (_dense_from_coo)."""
    n = radii.shape[0]
    dim = box.shape[0]
    inv_box = 1.0 / box
    cap = 4 * dim * dim * pairs.shape[0] + (2 * n * dim if walls else 0)
    rows = np.empty(cap, dtype=np.int64)
    cols = np.empty(cap, dtype=np.int64)
    vals = np.empty(cap)
    count = 0
    u = np.empty(dim)
    K = np.empty((dim, dim))
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        j = pairs[p, 1]
        if not _contact_block(x, i, j, radii, box, inv_box, periodic, alpha, epsilon, u, K):
            continue
        for a in range(dim):
            for b in range(dim):
                k = K[a, b]
                for side in range(4):  # (i,i) +K, (j,j) +K, (i,j) -K, (j,i) -K
                    ra = (i if side == 0 or side == 2 else j) * dim + a
                    cb = (i if side == 0 or side == 3 else j) * dim + b
                    fr = free_pos[ra]
                    fc = free_pos[cb]
                    if fr < 0 or fc < 0:
                        continue
                    rows[count] = fr
                    cols[count] = fc
                    vals[count] = k if side < 2 else -k
                    count += 1
    if walls:
        for i in range(n):
            R = radii[i]
            for a in range(dim):
                q = x[i * dim + a]
                f = free_pos[i * dim + a]
                if f < 0:
                    continue
                for wall in range(2):
                    c = _wall_curvature(q, R, box[a], wall, alpha, epsilon)
                    if c != 0.0:
                        rows[count] = f
                        cols[count] = f
                        vals[count] = c
                        count += 1
    return rows[:count].copy(), cols[:count].copy(), vals[:count].copy()


@numba.njit(cache=True)
def _own_blocks(x, pairs, particles, radii, box, periodic, walls, alpha, epsilon):
    """(k, dim, dim): the diagonal dim x dim Hessian block of each of the k ``particles`` (its own curvature: +K
    of every contact pair it is in, and its wall overlaps), with the same K as _hessian_coo, without building the
    Hessian (a refinement relaxes tens of rattlers at every trial point: the full sparse Hessian was 40 % of a
    refinement's time at N = 4096)."""
    n = radii.shape[0]
    dim = box.shape[0]
    inv_box = 1.0 / box
    slot = np.full(n, -1, dtype=np.int64)
    for s in range(particles.shape[0]):
        slot[particles[s]] = s
    out = np.zeros((particles.shape[0], dim, dim))
    u = np.empty(dim)
    K = np.empty((dim, dim))
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        j = pairs[p, 1]
        if slot[i] < 0 and slot[j] < 0:
            continue
        if not _contact_block(x, i, j, radii, box, inv_box, periodic, alpha, epsilon, u, K):
            continue
        for side in (i, j):
            if slot[side] >= 0:
                out[slot[side]] += K
    if walls:
        for s in range(particles.shape[0]):
            i = particles[s]
            for a in range(dim):
                for wall in range(2):
                    out[s, a, a] += _wall_curvature(x[i * dim + a], radii[i], box[a], wall, alpha, epsilon)
    return out


# -- one dispatch per query (the small systems' refinements ask for them at every trial point) -----------------
@numba.njit(cache=True)
def _dense_hessian(x, radii, box, periodic, alpha, epsilon, free_pos, nfree, n_cells, strides, table):
    """The dense free-DOF Hessian at x: contact search, sorted pairs, _hessian_coo and _dense_from_coo in one
    compiled call (the same arithmetic in the same order as calling them one by one)."""
    pairs = _sorted_pairs(_contacts_cells(x, radii, box, periodic, n_cells, strides, table), radii.shape[0])
    rows, cols, vals = _hessian_coo(x, pairs, radii, box, periodic, not periodic, alpha, epsilon, free_pos)
    return _dense_from_coo(rows, cols, vals, nfree)


@numba.njit(cache=True)
def _rattlers_at(x, radii, box, periodic, n_cells, strides, table):
    """_rattlers of the configuration x (its contacts and, in a walled box, its wall contacts) in one call."""
    pairs = _contacts_cells(x, radii, box, periodic, n_cells, strides, table)
    if periodic:
        walls = np.empty(0, dtype=np.int64)
    else:
        walls = _wall_contacts(x, radii, box)[:, 0].copy()
    return _rattlers(radii.shape[0], box.shape[0], pairs, walls)


@numba.njit(cache=True)
def _min_image_difference(a, b, side):
    """a - b per coordinate with the minimum image of period ``side`` (every entry periodic): SoftDisks.displacement
    of two configurations in one call, the same operations in the same order as its numpy path."""
    d = np.empty(a.shape[0])
    for q in range(a.shape[0]):
        v = a[q] - b[q]
        shift = v / side[q]
        shift += 0.5
        shift = np.floor(shift)
        shift *= side[q]
        d[q] = v - shift
    return d


@numba.njit(cache=True)
def _free_state_at(X, E, G, args, free_index, radii, box, periodic, n_cells, strides, table):
    """What a refinement judges at a trial point, in one call: the kernel's E and G for the one configuration
    X (1, ndof), the gradient over the free DOF, its max |.| (NaN if any entry is NaN, as np.max gives), and the
    rattler mask (_rattlers_at)."""
    soft_disks_kernel(X, E, G, args)
    gf = np.empty(free_index.shape[0])
    top = 0.0
    nan = False
    for k in range(free_index.shape[0]):
        v = G[0, free_index[k]]
        gf[k] = v
        a = abs(v)
        if a > top:
            top = a
        elif a != a:
            nan = True
    return gf, (np.nan if nan else top), _rattlers_at(X[0], radii, box, periodic, n_cells, strides, table)
