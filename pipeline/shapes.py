"""Parallelograms by perceptual organisation: corners, U-shapes, parallelograms (paper II.C).

Line segments are grouped bottom-up, as the paper's Figure 3 describes:

1. **Parts.** A part is a line with a side. As in the paper, a steep line (``|dx| < |dy|``) has a
   left and a right side (smaller / larger x at the same row), a flat line an upper and a lower
   side (smaller / larger y at the same column). Side ``+1`` is right (steep) or below (flat).
   This is exactly the half-plane on one side of the line's infinite extension, so it is computed
   with the line's *canonical normal* (the unit normal pointing to +x for a steep line, to +y for
   a flat one).
2. **Corners.** Two lines a, b whose infinite extensions meet at P. The paper's beliefs::

       Bel_a1 = 1 - dist(P, P_a0) / dist(P, P_a1)      P_a0 the end of a nearer to P, P_a1 the other
       Bel_a2 = 1 if dist(P, P_a1) > lenTh else 0
       Bel_b1, Bel_b2 likewise for b
       Bel(C) = min(Bel_a1, Bel_a2, Bel_b1, Bel_b2)

   The printed formula has typos (``dist(P, P)`` and ``= 1`` in Bel_a1, the roles of ``P_b0``
   and ``P_b1`` swapped for b, and ``min{Bel_a0, Bel_a1, Bel_b0, Bel_b1}`` naming beliefs that
   were never defined). The reading above is the one the text supports: the gap between a
   line's end and the intersection relative to the line's reach, and lenTh "the minimum side
   length of an accepted corner" (Figure 4 itself is not in our copy of the paper). The corner's
   parts are (a, the side of a holding b's far end) and (b, the side of b holding a's far end).
3. **U-shapes.** Two corners sharing a part (same line b, same side), at opposite ends of b, with
   arms a and c. The paper's parallel belief ``Bel(P) = 1 - angle(a, c) / Angle`` when a lies on
   c's proper side and c on a's (else 0), and ``Bel(U) = min(Bel(C1), Bel(C2), Bel(P))``.
4. **Parallelograms.** Two U-shapes with the same arm parts and different bases b, d (at opposite
   ends of the arms) close a parallelogram a-b-c-d; its belief is the min of the two U-shapes'
   beliefs and ``Bel(P)`` of b and d, i.e. the min over its four corners and both pairs of sides.
5. **Complementation.** A U-shape used by no closed parallelogram and with a belief above
   ``complement_belief_min`` is closed by a synthetic fourth side parallel to its base, placed at
   the ends of its arms.
6. **Conflicts**, in the paper's four rules: block-off (on corners, before U-shapes), then
   neighbour-absorb (on complemented sides), outer contour and higher belief (on parallelograms).

Grouping goes through spatial indices, never over all pairs of lines: corner candidates are pairs
of end points close enough for a belief above ``corner_belief_min`` (a uniform grid of end
points; in dense clutter a k-d tree's k-nearest query bounds the work); block-off, U-shapes and
parallelograms are pairs within small groups (sort by key, pairs within runs); lines near a
complemented side (absorbers) and, when enabled, T-junction stems come from a grid hash of the
segments; overlapping parallelograms from a sweep over their bounding boxes. Inherently
sequential steps (greedy suppression by belief, convex clipping, the grids, the per-candidate
tests of corners, block-off and absorb, edge sampling) are numba kernels, each with a
plain-Python / numpy reference the tests compare against.

Departures from the paper, and why. Numbers are from ``bench/bench_shapes.py`` (16 simulated
1024^2 tiles, 583 true roof and wall outlines, recall / precision at IoU 0.5) at the time of
tuning; they move with the line extractor. The paper's grouping alone (no ``edges``): recall
0.40, precision 0.23 (closed parallelograms alone: 0.08 / 0.54).

* **Absolute gap.** The paper's ``Bel_a1`` is relative only, so a 1000 px line could "meet" a
  partner 300 px away with belief 0.7. The gap is also measured against ``corner_gap_px``:
  ``Bel_a1 = 1 - gap / min(dist(P, P_a1), corner_gap_px)``, which also bounds the spatial search.
  The default is large (32 px) because extracted lines stop well short of corners (chains break
  where the edge turns, parapets double the edges): 12 px gives recall 0.28 instead of 0.41.
* **lenTh** (``corner_min_side_px``) is 20 px (4 m at 0.2 m): at 10 px, cars, parking stalls and
  road markings outnumber buildings (recall 0.43 but precision 0.11 instead of 0.23).
* **Block-off rule** (Figure 7a): a corner (a, c) whose vertex lies beyond a's end is deleted when
  a line b forming a corner at the same end of a crosses the gap between a's end and the vertex
  (``block_tolerance_px`` of slack). The paper only says "b blocks a and c"; crossing the bridged
  gap is what blocking means.
* **Twin sides** (``twin_*``). A light parapet shows a roof side as two near-parallel lines
  2-4 px apart (its inner and outer edge), extracted in turn along the side, and a line fused
  with a neighbour's collinear edge runs on past the corner: a roof's corners then lie on
  different lines of one side, one twin blocks the other's corner (block-off), and no U-shape
  forms. Lines of at least ``twin_min_length_px`` that meet one line's end in corners, within
  ``twin_max_angle_deg`` and ``twin_distance_px`` and overlapping, are grouped (connected
  components); block-off, U-shapes and closure then take a part to be a side of a group (the
  vertices are put back on the lines the sides are named by). On the bench (seeds 1-12, both
  offsets) roofs 0.754 -> 0.770 (held-out 0.665 -> 0.694), precision unchanged; 30 px instead
  of 50 px found more twins and more false closed parallelograms.
* **T-junctions** (off by default, ``corner_t_belief``): a line cut by the vertex far inside its
  extent can offer both pieces as arms, for roof edges fused with collinear edges of neighbours.
  At 0.7 it raises recall to 0.44 but lowers precision to 0.18 and doubles the time.
* **Complement placement.** The paper does not say where the fourth side goes. It is placed
  parallel to the base at the *longer* arm's reach (lines are truncated by occlusion and low
  contrast far more often than extended), and unequal arms lower the belief only by
  ``complement_agreement_weight`` (0.25). Capping the belief by the arms' full length ratio
  (weight 1) gives recall 0.32 instead of 0.41; during tuning, placing the side at the mean reach
  lost a further 0.01-0.03 of recall.
* **Neighbour-absorb** (Figure 7c): the synthetic side is replaced by the real line that covers
  it best (largest overlap, within ``absorb_distance_px`` and ``absorb_max_angle_deg``); the
  parallelogram's side then lies on that line, from arm to arm, which is how the absorbing line is
  "enlarged" (the input lines are not modified). The result keeps ``complemented=True`` (its
  corners were not found) but has four line ids and ``absorbed=True``.
* **Outer contour** (Figure 7b): a parallelogram sharing a line with a larger one and lying inside
  it (at least ``contain_min_fraction`` of its area) is deleted -- unless the larger one is
  complemented and the inner one closed: a guessed fourth side is no evidence against four real
  ones (during tuning: 27 instead of 13 correct closed ones, same recall) -- or the inner one
  is believed more by ``outer_belief_margin`` (eleventh session: with the learned ranking a
  roof believed 0.99 was deleted inside a larger candidate sharing its edge, itself lost).
* **Higher belief** (Figure 7d): the conflict test is polygon IoU above ``overlap_iou_max``
  (a roof and its facade share a line but do not overlap, so shared lines alone would be a wrong
  conflict test); conflicts are resolved greedily in order of belief (on ties closed before
  complemented, then larger first).
* U-shapes and closures also check that the corners lie in order along the shared line (at least
  lenTh apart); parallelograms that are not convex are dropped; with ``image_shape`` given,
  corners and parallelograms with a vertex more than ``corner_gap_px`` outside the image are
  dropped.
* The lines' ``normal`` (gradient polarity) is not used: a facade lies between a roof and the
  ground, so its sides' polarities are not predictable. On the bench, 37 % of the correct
  complemented parallelograms have all sides of one polarity, against 41 % of the false ones:
  no cue.

Evidence stage (``organise(..., edges=EdgeMap)``; beyond the paper, which uses lines only). On
the simulated bench the paper's grouping is capped by the lines, not by the grouping: only 43 %
of the true outlines have a candidate at IoU 0.5 at all, because a facade's bottom (the ground
line) is covered by a line on 33 % of the facades (its vertical edges on 62 %, its top, the roof
edge, on 91 %), while the gradient shows the bottom on 80 % of them. And most complemented
parallelograms are false (79 %). The evidence stage therefore looks at the image:

* **Edge support.** A side is supported at a sample (1 per px) when a pixel within
  ``evidence_band_px`` across it has a gradient component across the side of at least
  ``evidence_gradient_min`` and a direction within ``evidence_max_angle_deg`` of the side's
  normal; the support is the supported fraction of the side's length (a numba kernel, with a
  numpy reference). A complemented side's support caps the belief (``evidence_sides``).
* **Vanishing point of verticals.** Under the camera of CONVENTIONS.md horizontal edges keep
  their direction (the street grid's two families) while vertical edges converge to the nadir
  ``(u0, v0)`` -- which is why "parallel within Angle" is a poor test of a facade's vertical
  sides. The point is estimated from the lines (:func:`vertical_vanishing_point`; or given as
  ``vanishing_point``); on the bench it is found within 0.5 degree in 44 of 48 off-nadir tiles,
  never wrong there, and is left out (None) in the other 4.
* **Facades hanging from lines** (the paper has no such step): every horizontal line (and chain
  of collinear fragments) is taken as a roof edge; its vertical sides are the rays from its ends
  to the vanishing point, followed by a kernel along the edge evidence until the vertical edge
  ends; the bottom is the top's homothety about the vanishing point (both vertical edges end at
  the ground), placed there and refined by its own support. This is the main gain in recall:
  facades are 0.30 -> 0.59 of the walls.
* **Facade / roof semantics.** With a vanishing point, a parallelogram with two opposite sides
  on rays is a facade, one with none is horizontal (roof or ground), others are neither
  (``mixed_belief``). A horizontal one is believed a roof only if a facade hangs from one of its
  sides or a vertical edge hangs from one of its nadir-facing corners (``unattached_belief``
  otherwise: a piece of ground meets facades at their bottom, never at their top). A facade is
  believed only if its top is a roof's side or its top line forms a corner with a line reaching
  away from the nadir (``unattached_facade_belief``; window rows and kerbs rarely do: on tuning
  this kept 90 % of the correct facades and removed 61 % of the false ones). These are the
  roof-facade pairs reinforcing each other, as caps of the belief by min. A horizontal one
  with a nadir-facing side on the tile border is not capped (``roof_border_facing``: its
  facades lie beyond the tile; train roofs 0.727 -> 0.754, held-out unchanged). "On a ray"
  is a deviation within ``facade_ray_tolerance_deg``, but under a far nadir the rays through
  a 100 px roof's two opposite sides differ by ~1.5 degrees, so a roof with sides along the
  rays was a "facade" or "mixed": a pair of opposite sides that is parallel although its rays
  meet at the vanishing point at ``parallel_sides_min_deg`` or more is no pair of verticals
  (``parallel_sides_fraction``; a wall's verticals converge). Seeds 1-12: roofs 0.866 ->
  0.893, recall 0.744 -> 0.753, precision 0.582 / 0.715 -> 0.580 / 0.714; held-out 0.675 ->
  0.680 (roofs 0.779 -> 0.804), 0.501 / 0.621 -> 0.500 / 0.619.
* **Outer contour for facades.** A facade inside a larger accepted facade is deleted even
  without a shared line (facades hanging from window rows share only the rays).

Further evidence-stage steps (beyond the paper; each measured on seeds 1-8 only, numbers in
the commit log):

* **Shared lean** (:func:`_shared_lean_facades`). The walls of a flat-roofed building end at the
  ground: their bottoms are the roof outline's homothety about the nadir with one ratio. A top
  with no accepted facade whose end meets an accepted facade's top at a roof corner (both
  facing the vanishing point across the roof) is hung with that facade's ratio, refined on the
  bottom's support, and believed by ``min(shared vertical, max(bottom, far vertical))`` -- no
  bottom line and no second vertical edge are required. Recall 0.611 -> 0.648.
* **Extended tops** (:func:`_extended_facades`). A roof edge extracted over part of its length
  gives a too narrow facade; the top of an accepted facade is followed along its own edge
  evidence (``facade_extend_px``) and the wider facade, same lean, competes. 0.648 -> 0.674,
  precision up as well (the narrow one was a false positive).
* **One vertical line** (:func:`_vertical_line_facades`). Of the walls that never got a
  candidate most have a line on the roof edge and at most one on a vertical edge. A top whose
  end meets a line pointing to the vanishing point (``vline_*``) is hung with that line's
  lean; the far vertical and the bottom are synthesised and believed by
  ``min(vertical, max(bottom, far vertical))``, together with the ray-run facades (same
  semantics and conflicts). Recall 0.676 -> 0.686 (held-out 0.559 -> 0.573, don't-care
  precision 0.662 -> 0.655, held-out 0.525 -> 0.524), ~20 ms on the dense tile.
* **Roof walls** (:func:`_roof_walls`). The walls of a flat roof share one relief
  displacement, and a roof candidate's sides are tops even where no line lies on them (a
  complemented roof's synthetic side). Each horizontal candidate that passed geometry and
  edge support (also one the semantic caps hold back) gets one lean, from an accepted facade
  hanging from it or from the vertical edges hanging from its visible sides' ends, chosen by
  the joint bottom support of all its visible sides (:func:`_roof_leans_nb`); its walls are
  believed like the line facades' and make the roof attached. On the 24 training tiles
  (seeds 1-12, two offsets): recall 0.685 -> 0.696, precision 0.537 / 0.645 -> 0.534 /
  0.640; held-out 0.573 -> 0.581, 0.436 / 0.524 -> 0.432 / 0.519 (sides carrying a facade
  found by geometry; by line ids, with the joint floor ``roof_wall_joint_min`` and candidate
  leans a band's half-width apart, the same on train, ~8 ms).
* **Lean search under the vertical edges** (:func:`_searched_facades`). A vertical edge
  often runs on past the wall's bottom (a shadow, a neighbour's edge), and the line facade
  tried only where it ends; for tops still without a facade every lean up to the shorter run
  is tried (2 px steps), believed by ``min(bottom, both runs)``. Train 0.696 -> 0.705,
  0.529 / 0.635; held-out 0.581 -> 0.583, 0.430 / 0.516; ~5 ms (no new ray sampling).
* **Farthest bottoms** (:func:`_farthest_facades`, ``farthest_*``). Of the missed train walls
  an oracle candidate would find and whose top is a top but that got no candidate, 21 of 28
  have a vertical edge run going on past the bottom (often to 1.5-3 times the lean; 5 have
  no run at either end, 2 only runs ending short), and the best-supported bottom inside the
  run is mostly a floor line. Under a nadir-facing side of an accepted roof whose line
  carries no accepted facade, the longest lean within the runs whose bottom support reaches
  ``farthest_support_min`` is hung (believed as the line facades, above
  ``farthest_belief_min``); and a facade inside a larger one of the same top stays when
  believed more (``facade_outer_margin``; the paper's outer contour rule deleted it). Train
  0.728 -> 0.733 (walls 0.702 -> 0.708), precision 0.583 / 0.710 -> 0.579 / 0.706; ~4 ms on
  the dense tile. Made for every top, or before the semantics, they added 10-20 false
  facades per true one. Chains of collinear fragments as short as ``facade_chain_min_px``
  (18 px) are tops when they span ``facade_min_top_px``: of the walls with no top, several
  had their roof edge only as 14-24 px pieces. Train 0.733 -> 0.736, 0.579 / 0.706 ->
  0.581 / 0.707; ~6 ms.
* **Gaps bridged by edges** (:func:`_gap_evidence`, ``corner_gap_*``). Lines stop short of
  corners where the chain breaks, not where the edge does; the paper's gap belief then keeps
  a U-shape with a 10-16 px gap below ``complement_belief_min``. For the U-shapes not closed,
  whose lines are all at least ``corner_gap_min_line_px``, a gap whose edge support along the
  line reaches ``corner_gap_support_min`` counts as line. Train 0.696 -> 0.701 (roofs 0.770 ->
  0.786), precision 0.646 -> 0.650; held-out 0.581 -> 0.585 (roofs 0.694 -> 0.707), 0.522 ->
  0.523; support 0.5-0.7 or no length rule kept 0.002-0.004 more recall for up to 0.02 less
  precision and twice the new candidates.
* **Corner completion** (:func:`_corner_completions`, ``lcomp_*``). Roofs with lines on all
  four sides were still missed where the lines are fragments (a side in 3-6 pieces ending
  10-30 px short of the corners): corners form at one or two vertices, no line spans a side
  from corner to corner, no U-shape forms. A horizontal rectangle is imaged as a rectangle
  under the strip camera, so a strong corner within ``lcomp_max_skew_deg`` of a right angle
  (not already two sides of a closed or complemented candidate) has its arms followed along
  the edge evidence and is completed into a parallelogram with two synthetic sides, each
  needing edge support; it must be compact (``lcomp_max_aspect``: every false one accepted on
  the training tiles was a street section between kerbs) and carry a wall or vertical edge
  (``lcomp_smooth``). Seeds 1-12: recall 0.728 -> 0.744 (roofs 0.824 -> 0.866), precision
  0.583 / 0.710 -> 0.582 / 0.715; held-out 0.667 -> 0.675 (roofs 0.752 -> 0.779), 0.508 /
  0.625 -> 0.501 / 0.621.
* **Corners across bridged gaps** (:func:`_gap_corners`, ``corner_gap_corners``; eleventh
  session). On validation seeds 29-40 most missed roofs had lines on all four sides: a side's
  line stops 16-32 px short of the corner (a parapet's twin edge takes over, a fixture's
  shadow breaks the chain), so the paper's gap belief is at most 0.5 and no corner, U-shape
  or parallelogram forms. Pairs of lines of at least ``corner_gap_min_line_px`` whose nearer
  ends lie within ``corner_gap_px`` of the vertex (gaps, not overshoots) get the gap belief
  with the edge-covered part of each gap counted as line (``corner_gap_support_min``), and
  those above ``corner_belief_min`` join the corners before block-off. And the corner
  completion sweeps each arm's far side (``lcomp_sweep``): the arm's edge run often goes on
  past the far corner (a neighbour's collinear edge) while its line stops short of it, so
  neither the line's reach nor the run's end is the far side; the far side swept outwards
  from ``lcomp_sweep_back_px`` before the line's end to the first supported position is a
  third choice per arm; an arm whose run ends at the tile border is swept on beyond it (a
  roof cut by the tile, ``lcomp_border_px``; the sweep's coarse screen now counts only the
  samples inside the tile, as its full test does). With the ranker retrained (same recipe,
  50,623 candidates) and ``ranker_min`` 0.29: seeds 29-40 0.781 / 0.537 -> 0.802 / 0.538
  (roofs 0.853 -> 0.914); held-out 0.750 / 0.537 / 0.613 -> 0.760 / 0.544 / 0.621 (roofs
  0.857 -> 0.892); ~+40 ms on the dense 4096^2 tile (the gap corners pair only lines of at
  least ``corner_gap_min_line_px``: pairing all end points at 64 px took 130 ms). T-junction
  arms (``corner_t_belief`` 0.85) with the ranker retrained were worse at equal precision
  (0.770 at 0.537) and doubled ``organise``. Also tried then, not adopted: walls hung after
  the ranking with the lean of any facade it believes whose top ends within 80 px of theirs
  (on validation, most walls under L-shaped roofs that no step makes have a top line and a
  believed sibling wall a median 49 px away, across the L's other wing, that the rules had
  not accepted): the oracle's reach 707 -> 726 of 842 and, ranked by the shipped model,
  recall 0.802 -> 0.822 at strict precision 0.538 -> 0.353 (0.806 / 0.523 for the lent walls
  above 0.7); a second ensemble trained on the lent walls alone (111,975 candidates, 3 %
  true) separated them no better (0.804 / 0.531 at 0.4), nor did retraining the one ensemble
  on them (0.783 / 0.521 at 0.30).
* **A verified vanishing point** (:func:`_verified_vanishing_point`, ``vp_verify_*``). Where
  the street grid runs within ~6 degrees of the rays to the nadir the lines give no
  vanishing point (2 of 200 training tiles, 1 of 120 of seeds 401-460, 5 of the 96 held-out
  ones) and those tiles lose their walls (with the true nadir given the held-out recall was
  0.784 against 0.760). The three best hypotheses of the vote, at least 20 degrees apart, that
  lie along the grid are each tried by organising the tile with them; the one whose facades
  the ranking believes (above ``vp_verify_belief``) at least ``vp_verify_min_facades`` times,
  ``vp_verify_ratio`` times as often as under any other, is taken. It recovered all three
  such training and validation tiles (recall there 0.32-0.46 -> 0.65-0.76); held-out 0.760 /
  0.544 -> 0.772 / 0.546, seeds 401-460 0.766 -> 0.768; hypotheses off the grid are tried too
  when 30+ lines pass through them (``vp_verify_min_lines_off_grid``: the vote's support was
  low, not its count): held-out 0.772 / 0.546 -> 0.777 / 0.550 (one more tile). The price: on
  176 simulated tiles at or 300 px from the nadir where the vote finds nothing it took a wrong
  point on 3 (false facades there: 12-32 more detections); on tiles 1,000 px off it found the
  nadir on 3 of the 7 the vote missed (recall there 0.39 -> 0.75). Trying only hypotheses with
  15+ lines through them took 1 wrong point instead of 3 there, the same on the validation
  tiles, but lost a held-out tile whose true point has fewer (0.780 -> 0.772): not kept. Only hypotheses with a
  support of at least ``vp_verify_min_support`` are tried: on a synthetic 4096^2 tile of boxes
  (no walls) trying its three (50-60 lines each, support 0.03-0.04) had cost 440 ms. Trying every hypothesis, not only
  those along the grid, took wrong points far more often (the band beside a building's
  shadow hangs like a wall under a far point in the sun's direction); neither the inliers'
  spread of directions nor their number separated those. A tile the vote rejects costs up to
  three more ``organise`` runs on the hypotheses along the grid.
* **Swept synthetic sides** (:func:`_place_complements`). A complemented side without edge
  support (the arms were truncated, on tuning by 13-77 px) is swept outwards along the arms to
  the first position with support above ``complement_reach_support``; roofs 0.65 -> 0.77.
* **Tile border.** A side along the image border needs no edge support (the face is cut by the
  tile there, and the truth is clipped to the tile too).
* **Walls whose roof lies beyond the tile** (:func:`_border_facades`, ``border_facades``). A
  tall wall at the border whose roof edge is outside the tile shows its bottom, its vertical
  edges running into the border and the border; every other step hangs a facade down from a
  top. A horizontal line with a vertical line starting near one of its ends
  (``border_facade_vline_*``, a work bound) is taken as a bottom; both rays away from the
  vanishing point must be supported up to the border (``border_facade_sides``), the top is
  the border (no support needed, and with ``border_top_attached`` no roof: any facade whose
  top lies on the border is attached). Of the 104 train walls cut by the border, 19 have
  their top wholly outside the tile and 2 of them were found (6 with the costlier settings
  ``border_facade_end_search_px`` 6, ``border_facade_extend_px`` 60,
  ``border_facade_vline_px`` 0: ~25 ms on the dense tile). Seeds 1-12: recall 0.730 ->
  0.732, precision 0.577 / 0.697 -> 0.569 / 0.694; held-out 0.615 -> 0.616, 0.480 / 0.584
  -> 0.473 / 0.580; ~5 ms on the dense tile. Most of these walls' vertical edges are
  supported over only ~half their length (beliefs ~0.5), which is what limits the step.
* **Vertices beyond the border** (``parallelogram_outside_px``). A face cut by the tile may
  have a vertex well outside it (a roof's far corner, where a complemented side meets an arm's
  extension); parallelograms were dropped beyond ``corner_gap_px`` (32 px) like corners.
  64 px: seeds 1-12 recall 0.732 -> 0.737 (roofs 0.813 -> 0.824), precision 0.569 / 0.694
  -> 0.563 / 0.692; held-out 0.616 -> 0.625 (roofs 0.748 -> 0.785), 0.473 / 0.580 -> 0.472 /
  0.578 (48 px: 0.735, 0.622; 100 px: the recall of 64 px, less precision).
* **Size rules.** Facades thinner than ``facade_min_thickness_px`` (area / longest side) or
  smaller than ``facade_min_area_px``, and complemented parallelograms with a side under
  ``complement_min_side_px``, are dropped: kerbs, crosswalk ends, cars and parking stalls
  make most of them (precision 0.432 -> 0.515 for 0.01 of recall). The area rule spares a
  facade whose longest side is at least ``facade_area_long_px`` (a long thin wall is no car:
  the thickness rule judges it); with it the area floor is 400 px^2 (train: walls < 10 px
  0.36 -> 0.39 at the precision of 400 px^2 for all).
* **The interior** (:func:`_row_texture`, :func:`_clutter`). A facade believed for the roof
  corner at its top alone (no accepted roof quad above it) must also show edges parallel to
  its top over ``facade_texture_min`` of its interior (window rows, floor lines): on the train
  tiles most false facades were strips of ground between kerbs, lane lines or car rows running
  along the rays (where a street family runs nearly along them). And a horizontal quad with no
  facade or vertical edge hanging from it is believed up to ``smooth_roof_belief`` instead of
  ``unattached_belief`` when its interior is smooth (``roof_clutter_*``: a roof whose walls
  were not found, not a parking lot, a yard or a street block), and one with more clutter
  than ``roof_clutter_ground`` is ground even with a facade or vertical edge hanging from it
  (a kerb, a car or a tree on a lot), nor does it make the facades hanging from it believed:
  train precision 0.562 / 0.679 -> 0.575 / 0.697 for no recall, held-out 0.455 / 0.554 ->
  0.473 / 0.582 (+0.002 recall). That precision pays for facades with no roof above them at
  all (no roof quad, no roof corner) believed up to ``textured_facade_belief`` when their
  rows are clear (``textured_facade_min``): train recall 0.697 -> 0.704, held-out 0.582 ->
  0.584 (precision 0.565 / 0.686 and 0.458 / 0.562; ~+12 ms on the dense tile, mostly the
  later facade steps on the facades it adds). Seeds 1-12: recall 0.685 ->
  0.693 (roofs 0.73 -> 0.78), precision 0.537 / 0.645 -> 0.561 / 0.678 (the texture rule
  alone: 0.681, 0.570 / 0.691); held-out 0.573 -> 0.578, 0.436 / 0.524 -> 0.457 / 0.556.
* **Believed facade contour** (:func:`_facade_contour`). A facade with half its area inside a
  larger accepted facade that is believed at least as much, and under 0.6 of its area
  (``facade_contain_*``), is the same wall hung from a window row or a fragment of the roof
  edge (or a stretch of ground in front of it): it goes. That precision pays for smaller and
  thinner facades (``facade_min_area_px`` 500 -> 300, ``facade_min_thickness_px`` 6 -> 5):
  train recall 0.704 -> 0.711 (walls < 10 px 0.30 -> 0.34), precision 0.565 / 0.686 -> 0.567
  / 0.689; held-out 0.584 -> 0.593 (walls < 10 px 0.13 -> 0.18), 0.458 / 0.562 -> 0.461 /
  0.566. With the interior evidence and these, the dense tile's ``organise`` takes ~11 ms
  more CPU than with all of them off (297 against 286 ms, minimum of 6, same run).
* **The roof beyond the top** (:func:`_beyond_top_clutter`, ``facade_roof_*``). A roof edge
  separates a wall from one smooth surface, the roof; a kerb, a lane line or a car row
  separates ground from ground. The band from ``facade_roof_near_px`` to
  ``facade_roof_far_px`` beyond a facade's top (away from the vanishing point) is sampled
  like a roof's interior (``roof_clutter_gradient``). On the train tiles (seeds 1-12, both
  offsets), of the facade candidates the semantics accepted, a band clutter above 0.5 marked
  647 of 1,267 false ones and 72 of 1,205 correct ones (the cue the roof corner, the roof quad
  and the rows lack); of those the cap held back (38 correct, 324 false), the band's clutter
  separated them better than the rows did (AUC 0.75 against 0.66), together with the support
  of the weaker vertical side (AUC 0.75: a strip between kerbs along the rays shows one
  strong side). So a facade whose band has more clutter than ``facade_roof_ground_min`` is
  capped at ``facade_roof_ground_belief`` whatever holds it; one with no roof quad or roof
  corner above it is attached when its band is smooth (``facade_roof_smooth_max``) and both
  its vertical sides are supported (``facade_roof_vertical_min``); and a line of at least
  ``facade_roof_top_min_px`` that forms no roof corner and is no parallelogram's side is a
  top when its band is smooth (``facade_roof_tops``: a roof edge whose roof was not found).
  The precision this gives pays for a less strict rows rule (``facade_texture_min`` 0.25 ->
  0.2, ``textured_facade_min`` 0.35 -> 0.3). Of the 57 true walls that the cap killed when
  given as perfect candidates, most have no candidate at IoU 0.5 at all (the cap is not what
  loses them); on the real candidates it held back only ~10 missed walls. Train recall 0.728
  -> 0.737 (walls 0.702 -> 0.712, roofs 0.824 -> 0.829), precision 0.583 / 0.710 -> 0.589 /
  0.712; held-out (96 tiles) 0.667 -> 0.668 (2,287 of 3,425), 0.508 / 0.625 -> 0.513 / 0.632.
  ~+5-10 ms CPU on the dense 4096^2 tile (~4 ms the tops' bands, ~3 ms the facades' bands).
  That precision also pays for ``complement_belief_min`` 0.75 -> 0.73: train 0.737 -> 0.741
  (roofs 0.834, walls 0.715), 0.589 / 0.712 -> 0.588 / 0.711; held-out 0.668 -> 0.669
  (2,292; roofs 0.756, walls 0.645), 0.513 / 0.632 -> 0.510 / 0.627; ~+5 ms.
* **Thin walls** (under 20 px thick; ~38 % of the true walls, ~half of the missed ones). The
  size rules apply to each lean hypothesis before the best lean per top is chosen
  (``facade_size_first``, :func:`_facade_size_ok`), and a thin facade inside a larger one is
  kept when believed more by ``facade_contour_thin_margin`` (``facade_contour_thin_px``).
  Seeds 1-12: recall 0.711 -> 0.716, precision 0.567 / 0.689 -> 0.567 / 0.690; held-out
  0.593 -> 0.599 (walls < 10 px 0.18 -> 0.22), 0.461 / 0.566 -> 0.464 / 0.570. On the train
  tiles walls under 5 px are out of reach (1 of 28 found; no tested rule separates them from
  kerbs), and 17 of the 112 missed thin walls there are cut by the tile border (their
  thickness, visible area over the unclipped longest side, is understated).
* **Learned ranking** (``ranker``; :mod:`pipeline.ranker`). The beliefs above are caps and
  mins of hand-set rules; as a ranking of the candidates they are poor: on unseen simulated
  tiles (validation seeds 29-40) the rule belief's ROC AUC for "matches a true roof or wall at
  IoU >= 0.5" is 0.65, and lowering ``evidence_belief_min`` *loses* recall (0.765 -> 0.752 at
  0.49 on seeds 1-12: the false candidates it lets through win the conflicts). An oracle that
  accepts exactly the true candidates reaches 0.80 there (0.82 on seeds 1-12): the rules
  discard true candidates they made. So every candidate that reaches the conflict rules gets
  :func:`candidate_features` (the rule beliefs and verdict among them) and a gradient-boosted
  tree ensemble's probability replaces its belief (AUC 0.94); ``ranker_min`` drops the
  unlikely ones, whatever the rules said (they may revive what the rules killed), and a
  candidate the rules accept with all four sides supported keeps its rule belief if that is
  higher (``ranker_keep_support``: the ensemble knows the simulator's windowed walls, not a
  plain wall with four clean edges). Trained by ``bench/train_ranker.py`` on seeds 1-28 and
  41-80 (45,337 candidates; 100 trees of depth 5); on seeds 29-40: recall 0.705 -> 0.768,
  strict precision 0.518 -> 0.540 at ``ranker_min`` 0.25 (0.759 / 0.570 at 0.30); on the
  bench's 96 held-out tiles 0.680 -> 0.732, 0.505 -> 0.527. Retrained in the tenth session on
  the lines of the lower edge thresholds (``pipeline.edges``: (2, 4) instead of (3, 6); 48,075
  candidates): on seeds 29-40 0.726 -> 0.781, 0.511 -> 0.537 at ``ranker_min`` 0.27 (the
  lowest with strict precision >= 0.53); held-out 0.699 -> 0.750, 0.501 -> 0.537. Tried without gain there: features of
  a candidate's duplicates (AUC 0.944, no recall gain at any precision), deeper / more trees,
  more candidates (relaxed ``evidence_belief_min`` / ``corner_belief_min`` /
  ``facade_min_top_px`` raise the oracle's reach to 0.84 but the ranker's recall at equal
  precision not at all), ranking before the facade stages (their donors; the oracle's reach
  falls: near-miss donors also make true walls). Cost: ~+100 ms CPU on the dense 4096^2 tile
  (features ~65 ms, 3,941 candidates; trees ~15 ms). Also tried: an IoU regressor, labels at
  IoU >= 0.6 or weighted by IoU (the same recall-precision curve), strong-edge supports at 4x
  the gradient threshold (none), intensity statistics inside the quad and in the bands beyond
  its top and below its bottom (+0.01 precision at equal recall: not worth passing the image),
  a learned choice among 11 leans of each accepted facade (the best lean would add 68 true
  walls on seeds 29-40; the learned choice found 37 and lost 33). Later, each with the ranker
  retrained and judged on seeds 29-40: walls hung with the lean of any accepted facade within
  40-80 px (L-shaped roofs: the oracle's reach 0.80 -> 0.82, ~170 candidates a tile, the
  ranker's curve unchanged), free tops extended along their own edge before hanging (reach
  +0.006), training without the candidates on don't-care faces (the same curve), relaxed corner
  completions (``lcomp_side_support`` 0.6, ``lcomp_belief_min`` 0.5, ``lcomp_search_px`` 2:
  roofs 0.853 -> 0.878 but recall at equal precision +0.004 only, for ~40 ms more on the dense
  tile) and more complemented U-shapes (``complement_belief_min`` 0.5-0.6: reach 0.83, the
  ranker's curve lower): not adopted. Ninth session (seeds 29-40): U-shapes also closed at the
  shorter arm's reach, for the rectangular parts of L-shaped roofs (a wall under an L roof is
  found at 0.67, under a found quad roof at 0.94; fed the true L parts, the roof-wall stage
  would make 34 of the 96 missed ones): parts among the candidates 27 -> 44 of 336, the
  walls' reach unchanged, recall 0.768 -> 0.772 at precision 0.540 -> 0.518 (ranker not
  retrained); and bottoms for walls seen edge-on (top within 15 degrees of the ray; 116 of
  645 walls, recall 0.47) from the edge support or the Canny mask at 1-14 px offsets: the
  smoothed roof edge hides a bottom 3-5 px away, with the true top only 48 % would reach IoU
  0.5. Not adopted. Tenth session: the candidates' reach bounds recall below the target:
  the true quads some candidate matches at IoU 0.5 (``bench_shapes --why``) are 0.799 of
  seeds 29-40 (recall 0.768: the ranking and conflicts keep 96 % of the reach) and 0.766 of
  the 96 held-out tiles (recall 0.732, 96 %). Tried for the reach, ranker not retrained unless
  said: one lean per group of tops joined at roof corners, transitively, convex or concave
  (an L-shaped roof's outline; the lean chosen by the joint bottom support of all the group's
  tops among its accepted facades' leans): reach 673 -> 676 of 842, recall 0.768 -> 0.767 at
  precision 0.541 -> 0.526 (of 45 missed walls that a line on the top and a found sibling's
  true lean would reach, 14 had a top in no roof corner and 10 got a wrong group lean); the
  shared lean also for tops that carry an accepted facade, and again after the later facade
  stages: reach of those 45 14 -> 17, recall 0.772 at 0.522 for ~1.8x organise; walls seen
  edge-on from two lines on rays a few px apart (their vertical edges; the strip between
  them): reach +1 (the pairs that would do reach 15 of 61 missed edge-on walls, mostly with
  short lines that do not overlap or lean alike); the ranker trained on 148 instead of 68
  seeds: 0.761 / 0.534 against 0.762 / 0.537 with the same recipe on 68 (the shipped model
  0.768 / 0.541); relaxed generation (``complement_belief_min`` 0.5, ``evidence_belief_min``
  0.3, ``facade_min_top_px`` 15) with the ranker retrained on it: the same curve (0.764 /
  0.524 at ``ranker_min`` 0.35, 0.789 / 0.447 at 0.25). 14 of the 842 true quads are walls
  under 3 px thick. Not adopted. Adopted instead: lower edge thresholds for the lines (2, 4):
  more roof edges that are dark on dark become lines, reach 0.799 -> 0.818 (held-out 0.766 ->
  0.790), recall with the retrained ranker 0.768 -> 0.781 at precision 0.541 -> 0.537 (held-out
  0.732 -> 0.750, 0.527 -> 0.537); see ``pipeline.edges``. On those lines, not adopted: the
  line fusing's offset 3 px instead of 2 (reach 0.818 -> 0.829, but with the ranker retrained
  0.780 / 0.538 against 0.781 / 0.537), a fusing angle of 6 degrees, smoothing sigma 0.5.
* **Work.** Edge support is sampled only for sides that can still change the outcome and only
  until a side cannot pass ``evidence_belief_min`` (:func:`_segment_support_nb`, same results);
  a line's facade bottoms only while they can beat its best so far (:func:`_best_bottoms_nb`;
  also the shared-lean bottoms and, by :func:`_group_max_support_nb`, the swept side's final
  positions); a ray's start window only while it can still pass.

With the defaults now (eleventh session: the gap corners and swept completions, the ranker
retrained on them, ``ranker_min`` 0.29, the verified vanishing point), the learned ranking
included (bench seeds 1-12 at offsets 3000,0 and 4500,1500: 24 tiles, 879 true quads, training
tiles of the ranker): recall 0.808 (roofs 0.95, walls 0.77), precision 0.623 strict / 0.700
don't-care; held-out (seeds 101-116, 201-216, 301-316: 96 tiles, 3,425 true quads): recall
0.780 (roofs 0.90, walls 0.75), precision 0.550 / 0.627 (0.760, 0.544 / 0.621 before the
vanishing point fallback and ``outer_belief_margin``, the candidates' reach then 0.802); seeds
401-460 (120 tiles, used for the last two choices) 0.771, 0.586 / 0.664. With ``ranker`` off (the rules, and no fallback): recall
0.767, precision 0.568 / 0.696; held-out 0.712, 0.496 / 0.613. Tenth session (edge thresholds (2, 4), ``ranker_min``
0.27): train 0.799, 0.630 / 0.706; held-out 0.750 (roofs 0.86, walls 0.72), 0.537 / 0.613, the
reach 0.790 (0.766 with the (3, 6) edges); rules 0.761, 0.577 / 0.703 and 0.699, 0.501 /
0.618. With the (3, 6)
edges and the previous model (ninth session): train 0.802, 0.594 / 0.669; held-out 0.732
(roofs 0.83, walls 0.70), 0.527 / 0.605; rules 0.765, 0.585 / 0.715 and 0.680, 0.505 / 0.625.
Before the corner completion, the parallel-sides
semantics, the roof beyond a facade's top, the farthest bottoms and the size-rule changes:
0.728, 0.583 / 0.710 (train) and 0.667, 0.508 / 0.625 (held-out; seeds 101-116 alone 0.620,
0.490 / 0.598). Before the interior evidence, the believed facade contour, twin sides, gap evidence, roof walls and
the thin-wall rules, the same sets gave 0.685, 0.537 / 0.645 (train), 0.634, 0.446 / 0.539
(held-out) and 0.573, 0.436 / 0.524 (seeds 101-116). Earlier figures, with the defaults of then:
on the 16 training tiles: recall 0.686 (roofs 0.73, walls 0.67), precision
0.540 strict / 0.655 don't-care (see ``bench/bench_shapes.py``); on 32 held-out tiles (seeds
101-116): recall 0.573 (roofs 0.67, walls 0.55), precision 0.436 / 0.524 (without the
vertical-line facades: 0.676, 0.542 / 0.662; held-out 0.559, 0.434 / 0.525). With
``complement_belief_min`` 0.6 instead of 0.75 (the previous default; 0.75 is the knee of 0.6-0.8
on the training tiles): train 0.686, 0.517 / 0.632, held-out 0.580 (roofs 0.71), 0.409 / 0.494
(before the further evidence steps: 0.542, 0.357 / 0.421; the paper's grouping alone: 0.386,
0.202 / 0.236). Walls thinner than 10 px (area / longest side) stay out of reach (held-out
recall 0.13). On the simulated 4096^2 tile of ``bench/bench_features.py`` (33,311 lines)
``organise`` took ~260 ms of CPU before the vertical-line facades, ~285 ms with them (the
``shapes`` stage time of ``extract_features``, minimum of 7: 259 against 282-287 ms in the same
runs; earlier: minimum of 9 on a loaded machine, against
~470 ms for the
code before the compiled kernels of 2026-12-13 in the same runs: with complement_belief_min
0.6 both give the same output; ~60 % of the rest is edge sampling: facade rays ~60 ms, facade
bottoms ~45 ms).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Any

import numba
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .edges import _prefetch
from .errors import InputError, ParameterError
from .params import param

__all__ = [
    "ShapeParams",
    "SHAPE_PARAM_CLASSES",
    "Corners",
    "Parallelograms",
    "Shapes",
    "organise",
    "part_sides",
    "vertical_vanishing_point",
    "SOURCE_CLOSED",
    "SOURCE_COMPLEMENTED",
    "SOURCE_FACADE",
    "quad_intersection_areas",
]

#: Largest coordinate magnitude accepted (px); keeps the grid hash's integer keys exact.
_MAX_COORD = 1e7
#: Work bound of one grid query (candidate pairs). Lines from the extractor never come near it
#: (each edge pixel supports one line); for pathological overlapping input the queries beyond it
#: get no candidates (a complemented side is then simply not absorbed).
_MAX_GRID_PAIRS = 4_000_000
#: Work bound of the conflict rules (pairs of parallelograms with overlapping x-extents). Beyond
#: it only the most believed candidates enter conflict resolution (pathological clutter only).
_MAX_CONFLICT_PAIRS = 2_000_000
#: Vanishing point estimation: hypotheses (pairs of lines) and lines scored against each.
_VP_HYPOTHESES = 512
_VP_MAX_LINES = 2000

#: Interior clutter (roof_clutter_*): at most this many samples along each side of the lattice.
_CLUTTER_N = 16
#: Where a parallelogram comes from (``Parallelograms.source``).
SOURCE_CLOSED, SOURCE_COMPLEMENTED, SOURCE_FACADE = 0, 1, 2


@dataclass(frozen=True)
class ShapeParams:
    """Parameters of corner, U-shape and parallelogram extraction (paper II.C)."""

    corner_gap_px: float = param(
        32.0, "largest gap (px) between a line's end and the corner vertex; the gap belief falls "
              "linearly to 0 at this gap (and at the line's own extent, as in the paper)",
        ge=1.0, le=256.0)
    corner_min_side_px: float = param(
        20.0, "lenTh: a corner's lines must reach farther than this (px) from the vertex (20 px "
              "= 4 m at the ADS40's 0.2 m: below that, cars and road markings dominate)", ge=0.0)
    corner_t_belief: float = param(
        0.0, "belief of a T-junction arm: a line that a corner's vertex cuts more than "
             "corner_gap_px inside offers both pieces as arms with this belief (not above "
             "corner_belief_min, e.g. 0: no T-junctions, as in the paper)", ge=0.0, le=1.0)
    corner_gap_evidence: bool = param(
        True, "with edges: the part of a corner's gap covered by edge evidence along the line "
              "does not lower the corner's belief")
    corner_gap_corners: bool = param(
        True, "with edges: line pairs whose gaps are too long for a corner (belief at most "
               "corner_belief_min, both nearer ends within corner_gap_px of the vertex) become "
               "corners when the edge evidence covers the gaps (see _gap_corners)")
    corner_gap_support_min: float = param(
        0.9, "with edges: ... a gap's edge support below this counts as none (on tuning 0.5-0.7 "
             "kept ~0.003 more recall for ~0.01-0.015 less precision)", ge=0.0, le=1.0)
    corner_gap_min_line_px: float = param(
        30.0, "with edges: ... only for U-shapes whose lines are all at least this long (px; "
              "shorter ones are mostly cars, stalls and markings: on tuning 0 px kept 0.002 more "
              "recall for twice the new complemented candidates on the dense tile)",
        ge=0.0)
    corner_min_angle_deg: float = param(
        20.0, "smallest angle between the two lines of a corner, degrees", gt=0.0, lt=90.0)
    corner_belief_min: float = param(
        0.5, "a corner is accepted if its belief is greater than this", ge=0.0, lt=1.0)
    corner_neighbours: int = param(
        16, "in dense clutter only this many nearest end points around each end point are "
            "considered (bounds the work; unused when end points are sparse)", ge=1, le=256)
    block_tolerance_px: float = param(
        2.0, "block-off rule: a line blocks a corner if it crosses the gap between a line's end "
             "and the vertex, reaching it within this tolerance (px); crossings this close to "
             "the vertex do not block", ge=0.0)
    twin_distance_px: float = param(
        4.0, "twin sides: near-parallel lines this close (px; the shorter's ends from the "
             "longer's line) that meet one line's end in corners are one side for block-off, "
             "U-shapes and closure (a light parapet's inner and outer edge; 0: off)",
        ge=0.0, le=16.0)
    twin_max_angle_deg: float = param(
        3.0, "twin sides: ... at most this angle apart, degrees", gt=0.0, le=15.0)
    twin_min_length_px: float = param(
        50.0, "twin sides: both lines at least this long (px; shorter ones are mostly "
              "clutter: on tuning 30 px added false closed parallelograms, and time)", ge=0.0)
    twin_min_overlap: float = param(
        0.3, "twin sides: ... overlapping along the longer by this fraction of the shorter",
        ge=0.0, le=1.0)
    parallel_max_angle_deg: float = param(
        15.0, "Angle: largest angle between opposite sides of a parallelogram, degrees "
              "(the parallel belief is 1 - angle / Angle; a facade's vertical edges converge "
              "towards the nadir by its width over its distance from the nadir)",
        gt=0.0, le=45.0)
    parallelogram_belief_min: float = param(
        0.3, "a closed parallelogram is accepted if its belief is greater than this",
        ge=0.0, lt=1.0)
    complement_belief_min: float = param(
        0.75, "a U-shape with no closed parallelogram is complemented if its belief (and its "
             "arms' length agreement) is greater than this; 1 disables complementation (0.6 "
             "keeps ~0.01-0.02 more recall for ~0.03 less precision on the bench; 0.73 gave "
             "train recall 0.761 -> 0.765 for 0.003-0.005 less precision with the corner "
             "completions and the facade_roof_* rules, ~5 ms more on the dense 4096^2 tile)",
        ge=0.0, le=1.0)
    complement_agreement_weight: float = param(
        0.25, "how much unequal arms lower a complemented parallelogram's belief: the belief is "
              "capped by 1 - weight * (1 - shorter arm / longer arm)", ge=0.0, le=1.0)
    complement_search_px: int = param(
        0, "with edges: a complemented parallelogram's synthetic side slides along the arms "
           "(parallel to the base) within +-this (px) to its best edge support (0: off)",
        ge=0, le=32)
    complement_reach_px: int = param(
        100, "with edges: a synthetic side still without edge support is swept outwards along "
           "the arms up to this (px) to the first position with support (truncated arms; 0: "
           "off)", ge=0, le=256)
    complement_reach_support: float = param(
        0.75, "with edges: ... the swept side's edge support must exceed this (a sweep meets "
             "chance edges: it is held to more than evidence_belief_min)", ge=0.0, lt=1.0)
    lcomp: bool = param(
        True, "with edges: complete strong right-angled corners whose arms follow the edges "
              "into parallelograms (two synthetic sides; roofs whose other corners the "
              "fragmented lines never formed)")
    lcomp_belief_min: float = param(
        0.7, "corner completion: least corner belief", ge=0.0, le=1.0)
    lcomp_max_skew_deg: float = param(
        5.0, "corner completion: largest departure of the corner from a right angle, degrees "
             "(a horizontal rectangle is imaged as a rectangle under the strip camera)",
        ge=0.0, le=45.0)
    lcomp_min_line_px: float = param(
        20.0, "corner completion: both lines of the corner at least this long (px)", ge=0.0)
    lcomp_reach_px: int = param(
        400, "corner completion: an arm is followed along its edge up to this far (px)", ge=1)
    lcomp_max_aspect: float = param(
        1.8, "corner completion: longest over shortest side at most this. Two synthetic sides "
             "are the weakest evidence of all, and on the training tiles every false one "
             "accepted was a street section or a block between parallel kerbs (aspect 1.7-6.7) "
             "while the true roofs had 1.0-1.7; a long roof still needs its third side's line "
             "(a U-shape)", ge=1.0)
    lcomp_smooth: bool = param(
        False, "corner completion: a completed quad with nothing hanging from it may be a "
              "smooth roof (smooth_roof_belief) like any horizontal quad; False: it needs a "
              "wall or vertical edge hanging from it")
    lcomp_side_support: float = param(
        0.75, "corner completion: the synthetic sides' edge support must exceed this",
        ge=0.0, lt=1.0)
    lcomp_sweep: bool = param(
        True, "corner completion: each arm's far side is also swept outwards from the arm's "
               "line end to the first position an edge supports (see _corner_completions)")
    lcomp_sweep_back_px: float = param(
        16.0, "corner completion (lcomp_sweep): the sweep starts this far before the arm's line "
             "end (a parapet's outer edge runs on past the far corner)", ge=0.0)
    lcomp_border_px: float = param(
        3.0, "corner completion (lcomp_sweep): an arm whose edge run ends within this of the "
             "tile border is swept on beyond it, up to parallelogram_outside_px", ge=0.0)
    lcomp_search_px: int = param(
        0, "corner completion: each synthetic side is placed at its best support within "
           "+-this (px, band steps)", ge=0)
    absorb_distance_px: float = param(
        6.0, "neighbour-absorb rule: a real line within this distance (px) of a complemented "
             "side replaces it", ge=0.0)
    absorb_max_angle_deg: float = param(
        10.0, "neighbour-absorb rule: largest angle between the complemented side and the "
              "absorbing line, degrees", ge=0.0, le=45.0)
    absorb_min_overlap: float = param(
        0.3, "neighbour-absorb rule: the absorbing line must cover at least this fraction of "
             "the complemented side", gt=0.0, le=1.0)
    contain_min_fraction: float = param(
        0.9, "outer contour rule: a parallelogram sharing a line with a larger one is deleted "
             "if at least this fraction of its area lies inside the larger one", gt=0.0, le=1.0)
    overlap_iou_max: float = param(
        0.5, "higher belief rule: parallelograms whose IoU exceeds this conflict, and only the "
             "one with the higher belief is kept", gt=0.0, le=1.0)

    # --- evidence stage (used only when organise() gets the gradient images, ``edges``) ---
    evidence_gradient_min: float = param(
        2.0, "evidence: an edge crosses a side at a sample if a pixel within evidence_band_px "
             "of it has a gradient component across the side of at least this (grey levels "
             "per px, Sobel/8 as in pipeline.edges)", gt=0.0)
    evidence_max_angle_deg: float = param(
        10.0, "evidence: ... and a gradient direction within this of the side's normal, "
              "degrees", gt=0.0, le=90.0)
    evidence_band_px: int = param(
        2, "evidence: how far (px) across a side an edge pixel may lie", ge=0, le=4)
    evidence_sides: str = param(
        "synthetic", "evidence: which sides' edge support (fraction of the side's length "
                     "crossed by an edge) caps the belief: 'synthetic' (complemented sides) or "
                     "'all'", choices=("synthetic", "all"))
    evidence_border_px: float = param(
        3.0, "evidence: a side whose both ends lie within this (px) of the same image border "
             "(or beyond it) needs no edge support (the face is cut by the tile there)",
        ge=-1.0, le=64.0)
    evidence_belief_min: float = param(
        0.5, "with edges: a parallelogram is accepted if its combined belief (geometry, edge "
             "support, facade / roof semantics) is greater than this", ge=0.0, lt=1.0)
    vp_estimate: bool = param(
        True, "with edges and no vanishing_point given: estimate the vanishing point of vertical "
              "edges from the lines")
    vanishing_point_x: float | None = param(
        None, "the vanishing point of vertical edges, x (px, tile frame): the nadir u0 of the "
              "camera (CONVENTIONS section 2) when the client knows it, e.g. from GPS/IMU; "
              "with vanishing_point_y it replaces the estimate from the lines, which needs "
              "vp_min_lines vertical edges of >= vp_min_line_px through one point (a tile "
              "of low-rise buildings, or with few of them, has none: no facades then; on "
              "simulated tiles of the real LoD2 models the true nadir given here doubled the "
              "recall, 0.045 -> 0.087, precision 0.065 -> 0.208); null: estimated",
        kind=float)
    vanishing_point_y: float | None = param(
        None, "the vanishing point of vertical edges, y (px, tile frame): the nadir v0; given "
              "together with vanishing_point_x; null: estimated", kind=float)
    vp_min_line_px: float = param(
        15.0, "vanishing point: lines shorter than this (px) do not vote", ge=2.0)
    vp_grid_exclusion_deg: float = param(
        1.0, "vanishing point: lines within this of the street grid's directions do not vote "
             "(horizontal edges, degrees)", ge=0.0, lt=45.0)
    vp_tolerance_deg: float = param(
        0.5, "vanishing point: a line votes if its extension passes within this angle of the "
             "point, degrees", gt=0.0, le=10.0)
    vp_max_distance_px: float = param(
        7000.0, "vanishing point: farthest distance from the tile centre (px). The nadir of a "
                "12,000 px ADS40 strip is at most ~6,000 px across the track from any tile "
                "centre in it; farther 'vanishing points' are nearly parallel street-grid "
                "edges, not verticals (on tuning, 10,000 px let 2 of 48 tiles pick one)",
        gt=0.0)
    vp_min_support: float = param(
        0.09, "vanishing point: accepted if the lines through it make up at least this "
              "fraction of the voting lines' length (below it, e.g. at the nadir, no facades)",
        ge=0.0, le=1.0)
    vp_min_lines: int = param(
        20, "vanishing point: ... and at least this many lines pass through it (on tuning, a "
            "tile at the nadir found a chance point of 15 lines with 11 % support)", ge=2)
    vp_verify_candidates: int = param(
        3, "vanishing point: when the lines do not support one (vp_min_support / "
           "vp_min_lines), this many hypotheses are considered and those along the street "
           "grid tried by organising the tile with each, with the ranker (see "
           "_verified_vanishing_point; 0: off)", ge=0, le=8)
    vp_verify_grid_deg: float = param(
        8.0, "vanishing point verification: only hypotheses within this of a street-grid "
             "direction (from the tile centre) are tried, degrees", ge=0.0, le=45.0)
    vp_verify_min_support: float = param(
        0.05, "vanishing point verification: only hypotheses with at least this support "
              "(vp_min_support's fraction) are tried (the recovered tiles' points had 0.06-0.11; "
              "a synthetic 4096^2 tile of boxes offers 50-60 lines at 0.03-0.04, and trying them "
              "cost 440 ms)", ge=0.0, le=1.0)
    vp_verify_min_lines_off_grid: int = param(
        30, "vanishing point verification: a hypothesis off the street grid is tried too "
            "when at least this many lines pass through it (the vote's support was low: on "
            "176 tiles at or near the nadir it took no further wrong point; with it the "
            "fallback found the nadir of 3 of 7 tiles 1,000 px off that the vote had missed)",
        ge=2)
    vp_verify_belief: float = param(
        0.7, "vanishing point verification: a facade counts when believed above this",
        ge=0.0, lt=1.0)
    vp_verify_min_facades: int = param(
        8, "vanishing point verification: the hypothesis must have at least this many "
           "facades believed above vp_verify_belief ...", ge=1)
    vp_verify_ratio: float = param(
        3.0, "vanishing point verification: ... and this many times as many as any other "
             "hypothesis", ge=1.0)
    facades: bool = param(
        True, "with a vanishing point: add facades hanging from horizontal lines")
    facade_min_top_px: float = param(
        25.0, "facades: shortest top line (px; a time bound: on tuning, seeds 1-12, 15 -> 20 "
              "px cost 0.002 recall for +0.013 don't-care precision, 20 -> 25 px (all stages) "
              "0.735 -> 0.728 recall for 0.695 -> 0.710 precision; each step ~15-20 ms less "
              "on the dense 4096^2 tile, which keeps /features there under 1 s)", ge=2.0)
    facade_horizontal_min_deg: float = param(
        3.0, "facades: a top line makes at least this angle with the ray to the vanishing "
             "point, degrees", ge=0.0, lt=90.0)
    facade_top_gap_px: float = param(
        24.0, "facades: collinear fragments of a top line whose ends are this close (px) also "
              "make one top spanning them (0: off)", ge=0.0)
    facade_min_lean_px: float = param(
        8.0, "facades: smallest height of a facade in the image (px; thinner walls are not "
             "resolved and their outlines are mostly noise; also the length of the vertical "
             "edge a roof corner must hang. With the interior evidence, 8 instead of 12 found "
             "4 more true walls on seeds 1-12 for 1 more false detection)", ge=1.0)
    facade_max_lean_px: float = param(
        300.0, "facades: largest height in the image (px; a 150 m tower 4,000 px from the "
               "nadir leans ~310 px)", ge=2.0)
    facade_start_px: int = param(
        14, "facades: a vertical edge must start within this many px of the top line's end and "
           "be supported over 60 % of the next this many px", ge=1)
    facade_end_search_px: int = param(
        3, "facades: the vertical edge is looked for at the top line's ends shifted by up to "
           "+-this (px) along the line (lines stop short of corners)", ge=0, le=16)
    facade_gap_px: int = param(
        10, "facades: a vertical edge ends at a gap in its edge support longer than this (px; "
            "cars, trees and window jambs interrupt it)", ge=0)
    facade_search_px: int = param(
        3, "facades: the bottom side is searched within +-this (px) of where the vertical "
           "edges end", ge=0, le=32)
    facade_vertical_weight: float = param(
        1.0, "facades: the belief uses w * better + (1 - w) * worse vertical edge support "
             "(1: one vertical edge suffices, the other is often against a same-coloured "
             "neighbour)", ge=0.0, le=1.0)
    facade_ray_tolerance_deg: float = param(
        1.5, "semantics: a side is vertical if it lies within this angle of the ray to the "
             "vanishing point, degrees", gt=0.0, le=10.0)
    parallel_sides_fraction: float = param(
        0.5, "semantics: two opposite sides parallel within this fraction of the angle at "
             "which their rays meet at the vanishing point are no verticals (a roof side along "
             "the rays; 0: off)", ge=0.0, le=1.0)
    parallel_sides_min_deg: float = param(
        0.8, "semantics: ... when that angle is at least this (degrees; below it parallel and "
             "converging sides cannot be told apart)", gt=0.0)
    unattached_belief: float = param(
        0.5, "semantics: belief cap of a horizontal parallelogram (no vertical side) with no "
             "facade hanging from it (ground, not a roof)", ge=0.0, le=1.0)
    roof_border_facing: bool = param(
        True, "semantics: a horizontal parallelogram with a nadir-facing side on the tile border "
              "is not capped at unattached_belief (its facades would lie outside the tile)")
    unattached_facade_belief: float = param(
        0.5, "semantics: belief cap of a facade that hangs from no horizontal parallelogram and "
             "whose top line forms no corner with a line reaching away from the vanishing point "
             "(no roof above it: a window row, a kerb)", ge=0.0, le=1.0)
    mixed_belief: float = param(
        0.0, "semantics: belief cap of a parallelogram with one vertical side, or adjacent "
             "vertical sides (neither a facade nor a horizontal face)", ge=0.0, le=1.0)
    shared_lean: bool = param(
        True, "with a vanishing point: hang further facades with the lean of an accepted "
              "facade meeting their top at a roof corner (the walls of a flat roof share one "
              "relief displacement)")
    shared_corner_px: float = param(
        16.0, "shared lean: the two tops' ends lie within this (px) of their lines' "
              "intersection", ge=0.0, le=64.0)
    outer_belief_margin: float = param(
        0.1, "outer contour rule, with the ranker: the inner parallelogram stays when believed "
             "more than the larger one by more than this (the higher-belief rule then judges "
             "the pair); "
             "negative: off, the paper's rule (on validation seeds 29-40 / 401-460: recall "
             "0.802 / 0.768 -> 0.803 / 0.771, strict precision 0.538 / 0.586 -> 0.540 / "
             "0.586; without the rule 0.772 at 0.553 on 401-460)", ge=-1.0, le=1.0)
    shared_search_px: int = param(
        2, "shared lean: the lean at the corner is refined within +-this (px) on the bottom's "
           "edge support", ge=0, le=16)
    vline_facades: bool = param(
        True, "with a vanishing point: hang further facades from a top and ONE vertical line "
              "(a line towards the vanishing point starting at an end of the top): the line "
              "gives the lean, the far vertical and the bottom are synthesised and verified "
              "by edge support")
    vline_corner_px: float = param(
        6.0, "vertical-line facades: the top's end lies within this (px) of the "
             "intersection of the top and the vertical line", ge=0.0, le=64.0)
    vline_gap_px: float = param(
        16.0, "vertical-line facades: ... and the vertical line's upper end within this (px) of "
             "it (vertical edges break up where the roof edge's contrast takes over)",
        ge=0.0, le=64.0)
    vline_min_px: float = param(
        60.0, "vertical-line facades: shortest vertical line used (px; on tuning 25 and 40 "
              "px added more false facades than true ones)", ge=1.0)
    vline_search_px: int = param(
        3, "vertical-line facades: the lean at the line's end is refined within +-this (px) on "
           "the bottom's edge support", ge=0, le=16)
    vline_sides: str = param(
        "max", "vertical-line facades: how the supports of the two synthesised sides (bottom, "
               "far vertical) combine before the min with the vertical line's own support "
               "(max: one suffices, as for the shared lean; min gained a third of the recall)",
        choices=("min", "max", "mean"))
    farthest_facades: bool = param(
        True, "with a vanishing point: under a nadir-facing side of an accepted roof quad whose "
              "line carries no accepted facade, hang a facade with the longest lean within "
              "the vertical edges' runs whose bottom is well supported (a wall ends at the "
              "ground, below its window rows and floor lines)")
    farthest_support_min: float = param(
        0.6, "farthest-bottom facades: the bottom's edge support reaches this (on train 0.5 "
             "and 0.7 found 2 fewer walls)", gt=0.0, le=1.0)
    farthest_belief_min: float = param(
        0.7, "farthest-bottom facades: a belief above this is needed (they come after the "
             "semantic caps; on train 0.6 found 2 more walls for 10 more false facades)",
        ge=0.0, lt=1.0)
    farthest_step_px: int = param(
        4, "farthest-bottom facades: leans are tried this many px apart (a work bound; at "
           "most 2 evidence_band_px + 1 leaves no bottom position unseen; on train 2 px found "
           "1 fewer wall, 6 px the same)", ge=1, le=16)
    facade_chain_min_px: float = param(
        18.0, "facades: shortest fragment (px) in a chain of collinear fragments taken as a top "
              "(the chain spanning at least facade_min_top_px; a roof edge cut into short "
              "pieces by shadows or trees). On train 25 -> 18 px found 3 more walls, same "
              "precision (15 and 12 px: the same walls, 2-8 more false facades); ~6 ms on the "
              "dense tile (more tops hung)", ge=2.0)
    facade_outer_margin: float = param(
        0.0, "outer contour rule: a facade inside a larger facade sharing its top line (another "
             "lean of the same top, not an outer contour) stays when believed more than it by "
             "this margin, and the higher-belief rule judges the pair (-1: off, the paper's "
             "rule for every pair)", ge=-1.0, le=1.0)
    parallelogram_outside_px: float = param(
        64.0, "a parallelogram with a vertex farther than this (px, at least corner_gap_px) "
              "outside the image is dropped (with image_shape; corners: corner_gap_px). A "
              "roof cut by the tile has its far vertex where its sides meet, often more than "
              "corner_gap_px out: on the train tiles 32 -> 64 px found 5 more quads, 2 of them "
              "roofs with a candidate at IoU >= 0.96 dropped for a vertex 35-38 px out",
        ge=0.0)
    border_facades: bool = param(
        False, "with a vanishing point: walls whose roof edge lies beyond the tile border: a "
              "horizontal line (the wall's bottom) whose rays away from the vanishing point "
              "reach one border within facade_max_lean_px gives a facade closed by the border "
              "(its top), believed by the edge support of the rays up to the border; off by "
              "default: on the train tiles, with border_top_attached, +2 quads for -0.008 "
              "strict precision and ~5 ms on the dense tile)")
    border_facade_sides: str = param(
        "min", "border facades: how the two vertical edges' supports (each 0 unless its run "
               "reaches the border) combine: 'min' (both needed) or 'max' (one suffices)",
        choices=("min", "max"))
    border_facade_extend_px: int = param(
        0, "border facades: each bottom line is also tried extended along its own edge "
            "evidence by up to this (px) at each end (0: off)", ge=0, le=512)
    border_facade_end_search_px: int = param(
        2, "border facades: the vertical edges are looked for at the bottom line's ends shifted "
           "by up to +-this (px) along the line", ge=0, le=16)
    border_facade_reach_px: int = param(
        20, "border facades: a vertical edge's run reaches the border when it ends within this "
            "(px) of it", ge=0, le=64)
    border_facade_vline_px: float = param(
        20.0, "border facades: only bottoms with a line towards the vanishing point (within "
              "border_facade_vline_deg) whose lower end lies within this (px) of one of the "
              "bottom's ends are tried (a work bound; 0: all)", ge=0.0)
    border_facade_vline_deg: float = param(
        2.0, "border facades: ... degrees", gt=0.0, le=10.0)
    border_facade_belief_min: float = param(
        0.6, "border facades: a border facade needs a belief above this (and above "
             "evidence_belief_min)", ge=0.0, lt=1.0)
    border_top_attached: bool = param(
        False, "semantics: a facade whose top side lies on the tile border is attached (its roof "
              "lies beyond the tile; as roof_border_facing for roofs)")
    facade_lean_search: bool = param(
        False, "with a vanishing point: tops whose line carries no accepted facade are hung with "
              "every lean (2 px steps) up to where both vertical edges' runs end, the best "
              "min(bottom, both runs' hit fractions) winning")
    facade_search_belief_min: float = param(
        0.6, "lean search: a searched facade needs a belief above this (and above "
             "evidence_belief_min)", ge=0.0, lt=1.0)
    roof_walls: bool = param(
        True, "with a vanishing point: hang walls from the visible sides of roof candidates "
              "(also sides with no line), one lean per roof (the walls of a flat roof share "
              "one relief displacement): an accepted facade's, or one offered by the vertical "
              "edges at the sides' ends, chosen on the joint bottom support")
    roof_wall_roofs: str = param(
        "accepted", "roof walls: which roof candidates: 'all' horizontal ones passing geometry and "
               "edge support, also those capped for lack of a facade, or 'accepted' ones only",
        choices=("all", "accepted"))
    roof_wall_joint_min: float = param(
        0.4, "roof walls: a roof's lean needs a joint bottom support (length-weighted over its "
             "visible sides) above this (-1: none; the kernel then samples the first lean in "
             "full)", ge=-1.0, lt=1.0)
    roof_wall_donors: str = param(
        "lines", "roof walls: a roof side carries an accepted facade when the facade's top is "
                 "the side's line ('lines') or lies along the side ('geometry', slower)",
        choices=("lines", "geometry"))
    roof_wall_step: str = param(
        "band", "roof walls: the candidate leans around an offered one are 1 px apart ('px') "
                "or evidence_band_px apart ('band': a bottom moved by less is seen by the same "
                "edge pixels)", choices=("band", "px"))
    roof_wall_search_px: int = param(
        2, "roof walls: a lean offered by a vertical edge's end is refined within +-this (px, "
           "at the roof's farthest visible corner) on the joint bottom support", ge=0, le=16)
    complement_min_side_px: float = param(
        30.0, "with edges: a complemented parallelogram with a side shorter than this (px) is "
              "dropped", ge=0.0)
    facade_min_area_px: float = param(
        400.0, "facades: a facade smaller than this (px^2) is dropped (before the interior "
               "evidence and the believed facade contour, 38 of the 45 accepted ones under "
               "500 px^2 were false; with them 300 px^2 and 5 px below found more thin walls; "
               "with the corner completions and the facade_roof_* rules 400 instead of 300: "
               "train recall 0.761 -> 0.759, precision 0.580 / 0.711 -> 0.586 / 0.716)",
        ge=0.0)
    facade_area_long_px: float = param(
        60.0, "facades: the area rule spares a facade whose longest side is at least this "
             "(px; a long thin wall is no car or parking stall: the thickness rule judges it; "
             "0: the area rule applies to all; with facade_min_area_px 400: train recall 0.759 "
             "-> 0.761, walls < 10 px 0.36 -> 0.39, precision 0.586 / 0.716 -> 0.584 / 0.714)",
        ge=0.0)
    facade_min_thickness_px: float = param(
        5.0, "facades: a facade thinner than this (area / longest side, px) is dropped", ge=0.0)
    facade_contour_thin_px: float = param(
        20.0, "facade contour: a facade thinner than this (area / longest side, px) lying "
              "inside a larger facade is kept when believed more than it by "
              "facade_contour_thin_margin (0: off)", ge=0.0)
    facade_contour_thin_margin: float = param(
        0.15, "facade contour: ... by more than this much belief", ge=0.0, le=1.0)
    facade_size_first: bool = param(
        True, "facades: apply the size rules (facade_min_area_px, facade_min_thickness_px) to "
              "each lean hypothesis before the best lean per top is chosen, not only to the "
              "chosen facade (a sliver lying along its own top no longer hides the wall)")
    facade_extend_px: int = param(
        100, "facades: an accepted facade's top is extended along its line while the edge "
           "evidence of the top continues, up to this (px) at each end, and the facade with "
           "the extended top (same lean) is a further candidate (0: off)", ge=0, le=512)
    attach_distance_px: float = param(
        3.0, "semantics: a facade hangs from a side if its top side lies within this (px)",
        ge=0.0)
    attach_max_angle_deg: float = param(
        3.0, "semantics: ... at most this angle from it, degrees", ge=0.0, le=45.0)
    attach_min_overlap: float = param(
        0.5, "semantics: ... and overlaps this fraction of the shorter of the two",
        gt=0.0, le=1.0)
    textured_facade_belief: float = param(
        0.6, "semantics: belief cap of a facade with no roof above it (no roof quad, no roof "
             "corner) whose interior shows rows parallel to its top (textured_facade_min); "
             "unattached_facade_belief otherwise (not above it: off)", ge=0.0, le=1.0)
    textured_facade_min: float = param(
        0.3, "semantics: ... those rows: at least this fraction of the interior samples (as "
              "facade_texture_min, stricter: the rows are the only evidence of a roof)",
        ge=0.0, le=1.0)
    facade_contain_believed_fraction: float = param(
        0.5, "outer contour rule for facades: a facade with at least this fraction of its "
             "area inside a larger accepted facade believed at least as much is deleted (1: "
             "only the contain_min_fraction rule)", gt=0.0, le=1.0)
    facade_contain_area_ratio: float = param(
        0.6, "outer contour rule for facades: ... and at most this fraction of its area",
        gt=0.0, le=1.0)
    smooth_roof_belief: float = param(
        0.6, "semantics: belief cap of a horizontal parallelogram with no facade or vertical "
             "edge hanging from it (capped at unattached_belief otherwise) whose interior is "
             "smooth (roof_clutter_max): a roof is one surface with a few fixtures, a piece of "
             "ground (parking lot, street block, yard) is cluttered with cars, trees and "
             "markings", ge=0.0, le=1.0)
    roof_clutter_max: float = param(
        0.2, "semantics: ... smooth: at most this fraction of its interior samples (a lattice "
             "of up to 16 x 16, one per ~4 px, 5 % of each side left out) has a gradient of "
             "at least roof_clutter_gradient", ge=0.0, le=1.0)
    roof_clutter_ground: float = param(
        0.25, "semantics: a horizontal parallelogram with more clutter than this (the fraction "
             "of roof_clutter_max) is ground even with a facade or vertical edge hanging from "
             "it (capped at unattached_belief; 1: off)", ge=0.0, le=1.0)
    roof_clutter_gradient: float = param(
        4.0, "semantics: ... grey levels per px (Sobel/8, as evidence_gradient_min)", gt=0.0)
    facade_texture_min: float = param(
        0.2, "semantics: a facade that hangs from no accepted roof quad (believed for the roof "
              "corner at its top alone) needs at least this fraction of its interior samples on "
              "an edge parallel to its top (window rows, floor lines; a strip of ground between "
              "kerbs or car rows running along the rays has few; 0: off)", ge=0.0, le=1.0)
    facade_texture_angle_deg: float = param(
        25.0, "semantics: ... an interior sample is on such an edge if its gradient, of at least "
              "evidence_gradient_min, lies within this angle of the top's normal, degrees",
        gt=0.0, le=90.0)
    facade_texture_column_px: float = param(
        4.0, "semantics: ... the interior is sampled along lines from the top to the bottom, "
             "one per this many px of the top (at least 2, at most 16)", gt=0.0)
    facade_texture_samples: int = param(
        128, "semantics: ... each line with 1 sample per px but at most this / 16 samples, "
             "evenly spread (the fraction needs no more; bounds the work on tall facades)",
        ge=64)
    facade_roof_near_px: float = param(
        8.0, "semantics: the roof beyond a facade's top is looked at in a band parallel to the "
             "top, on its far side from the vanishing point, from this (px; a parapet or the "
             "roof edge's own blur lies nearer) ...", ge=0.0, le=64.0)
    facade_roof_far_px: float = param(
        40.0, "semantics: ... to this (px) beyond the top; its clutter (the fraction of its "
              "samples with a gradient of at least roof_clutter_gradient, as roof_clutter_max) "
              "tells a roof (one smooth surface) from ground (cars, kerbs, markings, trees)",
        gt=0.0, le=256.0)
    facade_roof_smooth_max: float = param(
        0.05, "semantics: a facade with no roof quad or believed roof corner above it is attached "
             "when the band beyond its top has at most this clutter and both its vertical sides "
             "have edge support of at least facade_roof_vertical_min (0: off)",
        ge=0.0, le=1.0)
    facade_roof_vertical_min: float = param(
        0.5, "semantics: ... that support (a strip of ground between kerbs along the rays has "
             "one strong 'vertical' side, a wall's both are its corners)", ge=0.0, le=1.0)
    facade_roof_ground_min: float = param(
        0.6, "semantics: a facade whose band beyond the top has more clutter than this hangs "
             "from ground, not a roof: capped at facade_roof_ground_belief whatever else holds "
             "it (1: off)", ge=0.0, le=1.0)
    facade_roof_ground_belief: float = param(
        0.5, "semantics: ... that cap", ge=0.0, le=1.0)
    facade_roof_lattice: int = param(
        8, "semantics: ... the band is sampled on a lattice of at most this many samples along "
           "and across it (one per ~8 px; the clutter is a fraction thresholded far from "
           "0.5, a few dozen samples tell it; bounds the work on the ~2,000 bands of a "
           "16-Mpixel tile)", ge=2, le=_CLUTTER_N)
    facade_roof_tops: bool = param(
        True, "facades: also hang facades from lines that form no roof corner and are no "
               "parallelogram's side when the band beyond them is smooth "
               "(facade_roof_smooth_max): a roof edge whose roof was not found")
    facade_roof_top_min_px: float = param(
        40.0, "facades: ... only lines at least this long (px; a time bound)", ge=0.0)
    ranker: bool = param(
        True, "evidence: rank the candidates with the learned tree ensemble "
              "(pipeline/models/shapes_ranker.npz, trained by bench/train_ranker.py on "
              "simulated tiles): its probability that a candidate is a true roof or wall "
              "(IoU >= 0.5) replaces the rule belief before the conflict rules (false: the "
              "rule beliefs decide, as the paper's min / max combination)")
    ranker_keep_support: float = param(
        0.8, "ranker: a candidate the rules accept with every side's edge support at least "
             "this keeps its rule belief if the ranker believes it less (1.01: the ranker "
             "alone)", ge=0.0, le=1.01)
    ranker_min: float = param(
        0.29, "ranker: candidates with a probability at most this are dropped (chosen on "
              "validation seeds 29-40: 0.25 / 0.27 / 0.28 / 0.29 / 0.31 gave recall 0.804 / "
              "0.802 / 0.802 / 0.802 / 0.799 at strict precision 0.507 / 0.522 / 0.530 / 0.538 "
              "/ 0.551, the rules 0.749 / 0.507; 0.29 has the recall of 0.28, more precision)",
        ge=0.0, le=1.0)

    def validate(self) -> None:
        """Cross-field rules of a request's parameters (:func:`pipeline.params.parse_params`)."""
        if (self.vanishing_point_x is None) != (self.vanishing_point_y is None):
            raise ParameterError("params.vanishing_point_x and params.vanishing_point_y go "
                                 "together: give both (the nadir u0, v0) or neither")

    @property
    def vanishing_point(self) -> tuple[float, float] | None:
        """``(vanishing_point_x, vanishing_point_y)``, or None when not given."""
        if self.vanishing_point_x is None or self.vanishing_point_y is None:
            return None
        return (self.vanishing_point_x, self.vanishing_point_y)


SHAPE_PARAM_CLASSES = (ShapeParams,)


@dataclass(frozen=True)
class Corners:
    """Accepted corners.

    Attributes
    ----------
    vertex : (K, 2) float64
        Intersection of the two lines' infinite extensions, image frame (x, y).
    lines : (K, 2) int32
        Ids (indices into the input lines) of the two lines, smaller id first.
    belief : (K,) float32
        ``min(Bel_a1, Bel_a2, Bel_b1, Bel_b2)`` in (corner_belief_min, 1].
    """

    vertex: np.ndarray
    lines: np.ndarray
    belief: np.ndarray

    def __len__(self) -> int:
        return len(self.belief)


@dataclass(frozen=True)
class Parallelograms:
    """Accepted parallelograms, in order of decreasing belief.

    Attributes
    ----------
    vertices : (P, 4, 2) float64
        Corner points, **clockwise in the image** (positive shoelace sum in x, y with y pointing
        down). Side k runs from vertex k to vertex k+1 (mod 4) and lies on line ``lines[p][k]``.
        A closed parallelogram starts at its top-most vertex (smallest y, then smallest x); a
        complemented one is ordered so that its complemented side is the last, vertex 3 -> 0.
    belief : (P,) float32
        Combined belief (min over corners, parallel beliefs and, for a complemented one, the
        arms' agreement).
    complemented : (P,) bool
        Closed by complementation of a U-shape (paper II.C iv).
    absorbed : (P,) bool
        Complemented, and the synthetic side was then absorbed by a real line (neighbour-absorb
        rule); its ``lines`` then holds 4 ids, the absorbing line last.
    lines : list of tuple of int
        Ids of the supporting lines, side by side: 4 ids, or 3 for a complemented parallelogram
        whose fourth side (vertex 3 -> vertex 0) is synthetic, or 2 for a corner completion
        (sides 2 and 3 synthetic), or 1 for a facade (its top side, vertex 0 -> vertex 1).
    source : (P,) int8
        :data:`SOURCE_CLOSED`, :data:`SOURCE_COMPLEMENTED` (absorbed or not) or
        :data:`SOURCE_FACADE` (a facade hanging from a line, evidence stage only).
    sides : (P, 4) int64
        Line id of each side k (vertex k -> k+1), -1 for a synthetic side.
    """

    vertices: np.ndarray
    belief: np.ndarray
    complemented: np.ndarray
    absorbed: np.ndarray
    lines: list
    source: np.ndarray = None
    sides: np.ndarray = None

    def __post_init__(self):
        n = len(self.belief)
        if self.source is None:
            object.__setattr__(self, "source", np.where(
                np.asarray(self.complemented, bool), SOURCE_COMPLEMENTED,
                SOURCE_CLOSED).astype(np.int8).reshape(n))
        if self.sides is None:
            sides = np.full((n, 4), -1, np.int64)
            for k, ids in enumerate(self.lines):
                sides[k, : len(ids)] = ids
            object.__setattr__(self, "sides", sides)

    def __len__(self) -> int:
        return len(self.belief)


@dataclass(frozen=True)
class Shapes:
    """Result of :func:`organise`."""

    corners: Corners
    parallelograms: Parallelograms
    #: The vanishing point of vertical edges used (given or estimated), or None.
    vanishing_point: np.ndarray | None = None


# --------------------------------------------------------------------------------------------
# Small geometric helpers
# --------------------------------------------------------------------------------------------


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _shoelace(v: np.ndarray) -> np.ndarray:
    """Signed area of polygons (..., n, 2); positive = clockwise in the image (y down)."""
    return 0.5 * _cross(v, np.roll(v, -1, axis=-2)).sum(axis=-1)


def _intersect_lines(p: np.ndarray, u: np.ndarray, q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Intersection of the lines p + t u and q + s w (vectorised; callers exclude parallels)."""
    den = _cross(u, w)
    t = _cross(q - p, w) / den
    return p + t[..., None] * u


def _unique_int(x: np.ndarray) -> np.ndarray:
    """Sorted unique values of an integer array (sort-based; numpy's hash-based unique is slow
    on large int64 arrays)."""
    x = np.sort(np.asarray(x, np.int64))
    return x[np.r_[True, x[1:] != x[:-1]]] if len(x) else x


def _expand_ranges(start: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges ``[start_i, start_i + count_i)``: (owner i, position) of every element."""
    count = np.asarray(count, np.int64)
    total = int(count.sum())
    owner = np.repeat(np.arange(len(count)), count)
    offs = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(count) - count, count)
    return owner, np.repeat(np.asarray(start, np.int64), count) + offs


def _pairs_within_groups(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs (i, j), i != j unordered, of elements with equal ``keys``."""
    n = len(keys)
    if n < 2:
        e = np.zeros(0, np.int64)
        return e, e
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    first = np.r_[True, k[1:] != k[:-1]]
    gid = np.cumsum(first) - 1
    gstart = np.flatnonzero(first)
    gend = np.r_[gstart[1:], n]
    later = gend[gid] - np.arange(n) - 1  # elements after i in its group
    owner, pos = _expand_ranges(np.arange(n) + 1, later)
    return order[owner], order[pos]


def part_sides(p1: np.ndarray, p2: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The paper's side of ``points`` relative to each line (its *part* definition).

    Parameters
    ----------
    p1, p2 : (N, 2) float64
        Line end points.
    points : (N, 2) float64
        One query point per line.

    Returns
    -------
    (N,) int8
        +1 for the right side of a steep line (``|dx| < |dy|``) or the lower side (larger y) of
        a flat one, -1 for the other side, 0 on the line.
    """
    n = _canonical_normals(np.asarray(p2, float) - np.asarray(p1, float))
    return np.sign(_dot(n, np.asarray(points, float) - p1)).astype(np.int8)


def _canonical_normals(d: np.ndarray) -> np.ndarray:
    """Unit normals pointing to +x for steep lines, to +y for flat ones (the paper's sides)."""
    steep = np.abs(d[:, 0]) < np.abs(d[:, 1])
    n = np.column_stack([-d[:, 1], d[:, 0]])  # +90 degrees
    flip = np.where(steep, n[:, 0] < 0, n[:, 1] < 0)
    n[flip] *= -1
    ln = np.hypot(n[:, 0], n[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / np.where(ln > 0, ln, 1.0)[:, None]


@dataclass(frozen=True)
class _Lines:
    p1: np.ndarray
    p2: np.ndarray
    d: np.ndarray        # p2 - p1
    length: np.ndarray
    u: np.ndarray        # unit direction
    n: np.ndarray        # canonical unit normal (the paper's side +1)
    mid: np.ndarray
    valid: np.ndarray    # non-degenerate

    def __len__(self) -> int:
        return len(self.p1)


def _prepare(lines: Any) -> _Lines:
    try:
        p1 = np.asarray(lines.p1, dtype=np.float64)
        p2 = np.asarray(lines.p2, dtype=np.float64)
    except AttributeError as exc:
        raise InputError("lines must have p1 and p2 arrays of end points") from exc
    except (TypeError, ValueError) as exc:
        raise InputError(f"line end points must be numeric arrays: {exc}") from exc
    if p1.size == 0 and p2.size == 0:
        p1 = p1.reshape(0, 2)
        p2 = p2.reshape(0, 2)
    if p1.ndim != 2 or p1.shape[1:] != (2,) or p2.shape != p1.shape:
        raise InputError(
            f"line end points must be two (N, 2) arrays, got {p1.shape} and {p2.shape}")
    if not (np.isfinite(p1).all() and np.isfinite(p2).all()):
        raise InputError("line end points must be finite")
    if len(p1) and max(np.abs(p1).max(), np.abs(p2).max()) > _MAX_COORD:
        raise InputError(f"line end points must lie within +-{_MAX_COORD:g} px")
    d = p2 - p1
    length = np.hypot(d[:, 0], d[:, 1])
    valid = length > 1e-6
    with np.errstate(invalid="ignore", divide="ignore"):
        u = d / np.where(valid, length, 1.0)[:, None]
    return _Lines(p1, p2, d, length, u, _canonical_normals(d), 0.5 * (p1 + p2), valid)


# --------------------------------------------------------------------------------------------
# Spatial indices
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _line_pair_keys_nb(idx, i, j, n):  # pragma: no cover - compiled
    # End point pairs (i, j) -> keys a * n + b of their lines (a < b), pairs on one line left out.
    out = np.empty(len(i), np.int64)
    m = 0
    for k in range(len(i)):
        a = idx[i[k]] % n
        b = idx[j[k]] % n
        if a != b:
            out[m] = min(a, b) * n + max(a, b)
            m += 1
    return out[:m]


@numba.njit(cache=True, nogil=True)
def _grid_pair_keys_nb(pts, line, radius, n, u, p1, length, sin_min, reach, max_occ2=np.inf,
                       cos_min=-2.0):
    # pragma: no cover - compiled; see _grid_pair_keys_py
    # Keys a * n + b (a < b) of the lines of all point pairs within `radius` (distance <=
    # radius), pairs on one line left out, unsorted and with repeats. Uniform grid of cell
    # `radius`: each point meets the points of its own cell after it and of the 4 "forward"
    # neighbour cells (each unordered pair of cells once). Optionally gated as _corners gates
    # its candidates (sin of the lines' angle >= sin_min, both lines ending within `reach` of
    # their intersection), with a margin: the gated keys are a superset of what _corners keeps;
    # or as _collinear_chains gates its pairs (|cos| of the lines' angle >= cos_min).
    m = len(pts)
    cx = np.empty(m, np.int64)
    cy = np.empty(m, np.int64)
    for k in range(m):
        cx[k] = int(math.floor(pts[k, 0] / radius))
        cy[k] = int(math.floor(pts[k, 1] / radius))
    x0 = cx.min() - 1
    y0 = cy.min() - 1
    ny = cy.max() - y0 + 2
    key = (cx - x0) * ny + (cy - y0)
    nc = (cx.max() - x0 + 2) * ny
    dense = nc <= 4 * m + 65536
    if dense:
        # Counting sort by cell (stable, as the merge sort) and a table of cell starts.
        start = np.zeros(nc + 1, np.int64)
        for k in range(m):
            start[key[k] + 1] += 1
        for c in range(nc):
            start[c + 1] += start[c]
        fill = start[:-1].copy()
        order = np.empty(m, np.int64)
        for k in range(m):
            order[fill[key[k]]] = k
            fill[key[k]] += 1
    else:
        start = np.zeros(1, np.int64)
        order = np.argsort(key, kind="mergesort")
    sk = key[order]
    # Too dense (sum of squared cell counts above max_occ2): no keys, the caller falls back.
    occ2 = 0.0
    s = 0
    while s < m:
        e = s
        while e < m and sk[e] == sk[s]:
            e += 1
        occ2 += float(e - s) * float(e - s)
        s = e
    if occ2 > max_occ2:
        return np.empty(0, np.int64), False
    sp = np.empty((m, 2))
    sl = np.empty(m, np.int64)
    for k in range(m):  # gathered in cell order: the pair loops read memory in sequence
        sp[k, 0] = pts[order[k], 0]
        sp[k, 1] = pts[order[k], 1]
        sl[k] = line[order[k]]
    r2 = radius * radius
    gate = sin_min > -1.0 or reach < np.inf
    c_lo = cos_min - 1e-9
    s_lo = sin_min - 1e-9
    reach_hi = reach * (1.0 + 1e-9) + 1e-9
    # the own cell, then cells (+0, +1), (+1, -1), (+1, 0), (+1, +1)
    offs = np.array([1, ny - 1, ny, ny + 1], np.int64)
    lo_c = np.empty(5, np.int64)
    hi_c = np.empty(5, np.int64)
    cap = 4 * m + 16
    out = np.empty(cap, np.int64)
    cnt = 0
    s = 0
    while s < m:
        e = s
        while e < m and sk[e] == sk[s]:
            e += 1
        lo_c[0] = s
        hi_c[0] = e
        tests = 0
        for q in range(4):
            kk = sk[s] + offs[q]
            if dense:  # (the forward cells exist in the table: x0, y0 and ny leave margins)
                lo = start[kk]
                hi = start[kk + 1]
            else:
                lo = np.searchsorted(sk[e:], kk) + e
                hi = lo
                while hi < m and sk[hi] == kk:
                    hi += 1
            lo_c[q + 1] = lo
            hi_c[q + 1] = hi
            tests += hi - lo
        tests = (e - s) * (tests + e - s)
        if cnt + tests > cap:
            cap = max(2 * cap, cnt + tests)
            tmp = np.empty(cap, np.int64)
            tmp[:cnt] = out[:cnt]
            out = tmp
        for q in range(5):
            for i in range(s, e):
                j0 = i + 1 if q == 0 else lo_c[q]
                xi = sp[i, 0]
                yi = sp[i, 1]
                li = sl[i]
                for j in range(j0, hi_c[q]):
                    dx = xi - sp[j, 0]
                    dy = yi - sp[j, 1]
                    lj = sl[j]
                    if dx * dx + dy * dy <= r2 and li != lj:
                        a = min(li, lj)
                        b = max(li, lj)
                        if cos_min > -1.0:
                            if abs(u[a, 0] * u[b, 0] + u[a, 1] * u[b, 1]) < c_lo:
                                continue
                        if gate:
                            cr = u[a, 0] * u[b, 1] - u[a, 1] * u[b, 0]
                            if abs(cr) < s_lo:
                                continue
                            if reach < np.inf:
                                wx = p1[b, 0] - p1[a, 0]
                                wy = p1[b, 1] - p1[a, 1]
                                t = (wx * u[b, 1] - wy * u[b, 0]) / cr / length[a]
                                sb = (wx * u[a, 1] - wy * u[a, 0]) / cr / length[b]
                                if min(abs(t), abs(1.0 - t)) * length[a] > reach_hi:
                                    continue
                                if min(abs(sb), abs(1.0 - sb)) * length[b] > reach_hi:
                                    continue
                        out[cnt] = a * n + b
                        cnt += 1
        s = e
    return out[:cnt], True


def _grid_pair_keys_py(pts, line, radius, n, u, p1, length, sin_min, reach):
    """Reference for :func:`_grid_pair_keys_nb` (k-d tree pairs; the gate without margin), as
    sorted unique keys."""
    pr = cKDTree(pts).query_pairs(radius, output_type="ndarray").reshape(-1, 2)
    a, b = line[pr[:, 0]], line[pr[:, 1]]
    ok = a != b
    a, b = np.minimum(a[ok], b[ok]), np.maximum(a[ok], b[ok])
    cr = _cross(u[a], u[b])
    with np.errstate(divide="ignore", invalid="ignore"):
        w = p1[b] - p1[a]
        t = _cross(w, u[b]) / cr / length[a]
        s = _cross(w, u[a]) / cr / length[b]
        near = np.maximum(np.minimum(np.abs(t), np.abs(1 - t)) * length[a],
                          np.minimum(np.abs(s), np.abs(1 - s)) * length[b])
    ok = (np.abs(cr) >= sin_min) & ((near <= reach) | (reach == np.inf))
    return _unique_int(a[ok] * n + b[ok])


def _endpoint_line_pairs(L: _Lines, radius: float, k: int, sin_min: float = -2.0,
                         reach: float = np.inf, cos_min: float = -2.0
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Unique line pairs (a < b) having end points within ``radius`` of each other.

    ``sin_min`` / ``reach``: on sparse end points, pairs that :func:`_corners` would leave out
    at once (angle, both ends within ``reach`` of the intersection) may be left out here
    already (a superset of its survivors is returned: the corners are the same); likewise
    ``cos_min`` for :func:`_collinear_chains` (nearly parallel lines only)."""
    N = len(L)
    ends = np.concatenate([L.p1, L.p2])
    idx = np.flatnonzero(np.concatenate([L.valid, L.valid]))
    if len(idx) < 2:
        e = np.zeros(0, np.int64)
        return e, e
    pts = ends[idx]
    # Cheap upper bound of the pair count (grid occupancy, Cauchy-Schwarz) decides between the
    # exact all-pairs query (fast when sparse) and a k-nearest query (bounded when cluttered).
    # All pairs within the radius come from a uniform grid of cell max(radius, 1) (a compiled
    # kernel, ~3x faster than listing a k-d tree's pairs; the same pairs), which also checks
    # the bound on its cells.
    radius = float(radius)
    if radius < 1.0:  # (sub-pixel radii: the k-d tree's pairs; never in the pipeline)
        pr = cKDTree(pts).query_pairs(radius, output_type="ndarray").reshape(-1, 2)
        key = _unique_int(_line_pair_keys_nb(idx.astype(np.int64), pr[:, 0].astype(np.int64),
                                             pr[:, 1].astype(np.int64), N))
        return key // N, key % N
    key, sparse = _grid_pair_keys_nb(np.ascontiguousarray(pts), (idx % N).astype(np.int64),
                                     radius, N, L.u, L.p1, L.length, float(sin_min),
                                     float(reach), (64.0 * len(pts) + 1e5) / 4.5,
                                     float(cos_min))
    if sparse:
        key = _unique_int(key)
        return key // N, key % N
    # (An unbalanced tree builds in half the time and queries as fast on end points.)
    tree = cKDTree(pts, leafsize=32, balanced_tree=False, compact_nodes=False)
    kk = min(k + 1, len(pts))
    _, nb = tree.query(pts, k=list(range(1, kk + 1)), distance_upper_bound=radius)
    i = np.repeat(np.arange(len(pts)), kk)
    j = nb.ravel()
    ok = j < len(pts)
    i, j = i[ok], j[ok]
    key = _unique_int(_line_pair_keys_nb(idx.astype(np.int64), i.astype(np.int64),
                                         j.astype(np.int64), N))
    return key // N, key % N


def _t_junction_pairs(L: _Lines, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Unique line pairs (a < b) where an end point of one lies within ``radius`` of the other."""
    N = len(L)
    grid = _SegmentGrid(L, max(2.0 * radius, 8.0))
    ids = np.flatnonzero(L.valid)
    E = np.concatenate([L.p1[ids], L.p2[ids]])
    owner = np.concatenate([ids, ids])
    qi, li = grid.candidates(E, E, max_pairs=_MAX_GRID_PAIRS)
    stem = owner[qi]
    ok = stem != li
    qi, li, stem = qi[ok], li[ok], stem[ok]
    # Distance from the end point to the other segment.
    w = E[qi] - L.p1[li]
    t = np.clip(_dot(w, L.u[li]), 0.0, L.length[li])
    r = w - t[:, None] * L.u[li]
    ok = _dot(r, r) <= radius * radius
    a = np.minimum(stem[ok], li[ok])
    b = np.maximum(stem[ok], li[ok])
    key = _unique_int(a * N + b)
    return key // N, key % N


def _sample_segments(p1: np.ndarray, p2: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points along each segment at spacing <= ``step`` (both ends included): (owner, points)."""
    d = p2 - p1
    n = np.ceil(np.hypot(d[:, 0], d[:, 1]) / step).astype(np.int64) + 1
    owner, pos = _expand_ranges(np.zeros(len(n), np.int64), n)
    t = pos / np.maximum(n - 1, 1)[owner]
    return owner, p1[owner] + t[:, None] * d[owner]


@numba.njit(cache=True, nogil=True)
def _ranges_unique_nb(q, lo, hi, line, n_lines):  # pragma: no cover - compiled
    # For entries k (q[k] ascending): the unique line[lo[k]:hi[k]] per q, each q's lines sorted.
    total = 0
    for k in range(len(q)):
        total += hi[k] - lo[k]
    out_q = np.empty(total, np.int64)
    out_l = np.empty(total, np.int64)
    seen = np.full(n_lines, -1, np.int64)
    m = 0
    k = 0
    while k < len(q):
        start = m
        cur = q[k]
        while k < len(q) and q[k] == cur:
            for p in range(lo[k], hi[k]):
                e = line[p]
                if seen[e] != cur:
                    seen[e] = cur
                    out_q[m] = cur
                    out_l[m] = e
                    m += 1
            k += 1
        out_l[start:m] = np.sort(out_l[start:m])
    return out_q[:m], out_l[:m]


@numba.njit(cache=True, nogil=True)
def _segment_cells_nb(p1, p2, ids, cell):  # pragma: no cover - compiled; see _SegmentGrid
    # The (cell key, line) entries of _SegmentGrid: samples as _sample_segments takes them
    # (spacing cell / 2, both ends), sorted stably by key (counting sort on a dense rectangle
    # of cells, else a merge sort), repeats of a (key, line) dropped.
    step = cell / 2
    total = 0
    ns = np.empty(len(ids), np.int64)
    for k in range(len(ids)):
        i = ids[k]
        ns[k] = int(math.ceil(math.hypot(p2[i, 0] - p1[i, 0], p2[i, 1] - p1[i, 1]) / step)) + 1
        total += ns[k]
    cx = np.empty(total, np.int64)
    cy = np.empty(total, np.int64)
    ln = np.empty(total, np.int64)
    m = 0
    for k in range(len(ids)):
        i = ids[k]
        dx = p2[i, 0] - p1[i, 0]
        dy = p2[i, 1] - p1[i, 1]
        den = max(ns[k] - 1, 1)
        for s in range(ns[k]):
            t = s / den
            cx[m] = int(math.floor((p1[i, 0] + t * dx) / cell))
            cy[m] = int(math.floor((p1[i, 1] + t * dy) / cell))
            ln[m] = i
            m += 1
    keys = cx * (1 << 32) + (cy + (1 << 31))
    if total == 0:
        return keys, ln
    x0 = cx.min()
    y0 = cy.min()
    nx = cx.max() - x0 + 1
    ny = cy.max() - y0 + 1
    if nx * ny <= 4 * total + 65536:
        start = np.zeros(nx * ny + 1, np.int64)
        for k in range(total):
            start[(cx[k] - x0) * ny + (cy[k] - y0) + 1] += 1
        for c in range(nx * ny):
            start[c + 1] += start[c]
        order = np.empty(total, np.int64)
        for k in range(total):
            f = (cx[k] - x0) * ny + (cy[k] - y0)
            order[start[f]] = k
            start[f] += 1
    else:
        order = np.argsort(keys, kind="mergesort")
    out_k = np.empty(total, np.int64)
    out_l = np.empty(total, np.int64)
    n = 0
    for j in range(total):
        k = order[j]
        if n == 0 or keys[k] != out_k[n - 1] or ln[k] != out_l[n - 1]:
            out_k[n] = keys[k]
            out_l[n] = ln[k]
            n += 1
    return out_k[:n], out_l[:n]


class _SegmentGrid:
    """Grid hash of line segments: which lines pass within ``cell / 2`` of a query segment.

    Each segment is sampled at half-cell spacing and registered in every cell a sample falls in;
    a query samples its segment likewise and looks up the 3 x 3 cells around each sample. A line
    within distance r of the query is then always found when ``cell >= 2 r`` (sample spacing
    ``cell / 2`` puts a sample of each within ``cell / 4`` of the closest points).
    """

    def __init__(self, L: _Lines, cell: float, ids: np.ndarray | None = None):
        self.cell = float(cell)
        ids = np.flatnonzero(L.valid) if ids is None else ids[L.valid[ids]]
        # Samples come in line order: a stable sort by cell gives (cell, line) order (a compiled
        # kernel; _grid_entries_py is the numpy version).
        self.keys, self.line = _segment_cells_nb(L.p1, L.p2, ids.astype(np.int64), self.cell)
        self.n = len(L)
        self._table = None  # dense cell table, built on the first query (see _ranges)

    @staticmethod
    def _keys(c: np.ndarray) -> np.ndarray:
        return c[..., 0] * (1 << 32) + (c[..., 1] + (1 << 31))

    @classmethod
    def _grid_entries_py(cls, L: _Lines, cell: float, ids: np.ndarray):
        """Reference for :func:`_segment_cells_nb` (numpy)."""
        owner, pts = _sample_segments(L.p1[ids], L.p2[ids], cell / 2)
        keys = cls._keys(np.floor(pts / cell).astype(np.int64))
        line = ids[owner]
        order = np.argsort(keys, kind="stable")
        keys, line = keys[order], line[order]
        keep = np.r_[True, (keys[1:] != keys[:-1]) | (line[1:] != line[:-1])]
        return keys[keep], line[keep]

    def _ranges(self, c: np.ndarray, off: np.ndarray, keys: np.ndarray):
        """[lo, hi) of each of the 3 x 3 cells around the query cells ``c`` in the sorted keys:
        from a dense table of cell starts when the occupied cells span a small rectangle (the
        cells are sorted x-major like the keys, so the ranges are the binary search's), else by
        binary search."""
        if self._table is None and len(self.keys):
            cx = self.keys >> 32
            cy = (self.keys & 0xFFFFFFFF) - (1 << 31)
            x0, y0 = int(cx.min()) - 1, int(cy.min()) - 1
            nx, ny = int(cx.max()) - x0 + 2, int(cy.max()) - y0 + 2
            if nx * ny <= max(4 * len(self.keys), 1 << 16):
                flat = (cx - x0) * ny + (cy - y0)
                start = np.searchsorted(flat, np.arange(nx * ny + 1))
                self._table = (x0, y0, nx, ny, start)
            else:
                self._table = False
        if self._table:
            x0, y0, nx, ny, start = self._table
            cc = (c[:, None, :] + off[None, :, :]).reshape(-1, 2)
            gx, gy = cc[:, 0] - x0, cc[:, 1] - y0
            inside = (gx >= 0) & (gx < nx) & (gy >= 0) & (gy < ny)
            f = np.where(inside, gx * ny + gy, 0)
            lo = np.where(inside, start[f], 0)
            hi = np.where(inside, start[f + 1], 0)
            return lo, hi
        return np.searchsorted(self.keys, keys, "left"), np.searchsorted(self.keys, keys, "right")

    def candidates(self, q1: np.ndarray, q2: np.ndarray,
                   max_pairs: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Unique (query index, line id) pairs of lines near the query segments.

        With ``max_pairs``, queries are served in order until that many raw candidates; the
        remaining queries get none.
        """
        if len(q1) == 0 or len(self.keys) == 0:
            e = np.zeros(0, np.int64)
            return e, e
        owner, pts = _sample_segments(q1, q2, self.cell / 2)
        c = np.floor(pts / self.cell).astype(np.int64)
        off = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.int64)
        keys = self._keys(c[:, None, :] + off[None, :, :]).ravel()
        q = np.repeat(owner, len(off))
        lo, hi = self._ranges(c, off, keys)
        if max_pairs is not None:
            per_q = np.bincount(q, weights=hi - lo, minlength=len(q1))
            served = np.cumsum(per_q) <= max_pairs
            hi = np.where(served[q], hi, lo)
        # Unique lines per query with a last-seen marker (q ascending), then sorted by line.
        qi, li = _ranges_unique_nb(q.astype(np.int64), lo, hi, self.line, self.n)
        return qi, li

    def _candidates_py(self, q1, q2, max_pairs=None):
        """Reference for :meth:`candidates` (sort-based unique)."""
        owner, pts = _sample_segments(q1, q2, self.cell / 2)
        c = np.floor(pts / self.cell).astype(np.int64)
        off = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.int64)
        keys = self._keys(c[:, None, :] + off[None, :, :]).ravel()
        q = np.repeat(owner, len(off))
        lo = np.searchsorted(self.keys, keys, "left")
        hi = np.searchsorted(self.keys, keys, "right")
        if max_pairs is not None:
            per_q = np.bincount(q, weights=hi - lo, minlength=len(q1))
            served = np.cumsum(per_q) <= max_pairs
            hi = np.where(served[q], hi, lo)
        which, pos = _expand_ranges(lo, hi - lo)
        pair = _unique_int(q[which].astype(np.int64) * self.n + self.line[pos])
        return pair // self.n, pair % self.n


# --------------------------------------------------------------------------------------------
# Convex clipping and greedy suppression (numba kernels + plain-Python references)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _quad_inter_nb(A, B):  # pragma: no cover - compiled; checked against _quad_inter_py
    m = A.shape[0]
    out = np.zeros(m)
    cap = 32  # a convex quad clipped by 4 half-planes has <= 8 vertices; the cap guards the rest
    px = np.empty(cap)
    py = np.empty(cap)
    qx = np.empty(cap)
    qy = np.empty(cap)
    for k in range(m):
        n = 4
        for i in range(4):
            px[i] = A[k, i, 0]
            py[i] = A[k, i, 1]
        for e in range(4):
            ex0 = B[k, e, 0]
            ey0 = B[k, e, 1]
            ex1 = B[k, (e + 1) % 4, 0]
            ey1 = B[k, (e + 1) % 4, 1]
            nn = 0
            for i in range(n):
                cx = px[i]
                cy = py[i]
                nx = px[(i + 1) % n]
                ny = py[(i + 1) % n]
                dc = (ex1 - ex0) * (cy - ey0) - (ey1 - ey0) * (cx - ex0)
                dn = (ex1 - ex0) * (ny - ey0) - (ey1 - ey0) * (nx - ex0)
                if dc >= 0 and nn < cap:
                    qx[nn] = cx
                    qy[nn] = cy
                    nn += 1
                if (dc >= 0) != (dn >= 0) and nn < cap:
                    t = dc / (dc - dn)
                    qx[nn] = cx + t * (nx - cx)
                    qy[nn] = cy + t * (ny - cy)
                    nn += 1
            n = nn
            for i in range(n):
                px[i] = qx[i]
                py[i] = qy[i]
            if n == 0:
                break
        s = 0.0
        for i in range(n):
            s += px[i] * py[(i + 1) % n] - px[(i + 1) % n] * py[i]
        out[k] = 0.5 * s if n >= 3 else 0.0
    return out


def _quad_inter_py(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Reference for :func:`_quad_inter_nb`: Sutherland-Hodgman clipping in plain Python."""
    out = np.zeros(len(A))
    for k in range(len(A)):
        poly = [tuple(v) for v in A[k]]
        for e in range(4):
            (ex0, ey0), (ex1, ey1) = B[k, e], B[k, (e + 1) % 4]
            side = [(ex1 - ex0) * (y - ey0) - (ey1 - ey0) * (x - ex0) for x, y in poly]
            new = []
            for i, (c, dc) in enumerate(zip(poly, side)):
                nxt, dn = poly[(i + 1) % len(poly)], side[(i + 1) % len(poly)]
                if dc >= 0:
                    new.append(c)
                if (dc >= 0) != (dn >= 0):
                    t = dc / (dc - dn)
                    new.append((c[0] + t * (nxt[0] - c[0]), c[1] + t * (nxt[1] - c[1])))
            poly = new
            if not poly:
                break
        if len(poly) >= 3:
            nxt = poly[1:] + poly[:1]
            out[k] = 0.5 * sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(poly, nxt))
    return out


def quad_intersection_areas(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Intersection areas of pairs of convex quadrilaterals.

    Parameters
    ----------
    A, B : (M, 4, 2) float64
        Convex quadrilaterals, both clockwise in the image (positive :func:`_shoelace` area).

    Returns
    -------
    (M,) float64
        Area of ``A[k] & B[k]``.
    """
    A = np.ascontiguousarray(A, dtype=np.float64).reshape(-1, 4, 2)
    B = np.ascontiguousarray(B, dtype=np.float64).reshape(-1, 4, 2)
    if len(A) == 0:
        return np.zeros(0)
    return _quad_inter_nb(A, B)


@numba.njit(cache=True, nogil=True)
def _greedy_keep_nb(order, indptr, indices, alive):  # pragma: no cover - compiled
    removed = ~alive
    for i in order:
        if removed[i]:
            continue
        for k in range(indptr[i], indptr[i + 1]):
            removed[indices[k]] = True  # i is kept; every later conflicting one goes
    return ~removed


def _greedy_keep_py(order, indptr, indices, alive):
    """Reference for :func:`_greedy_keep_nb`."""
    removed = ~np.asarray(alive, bool).copy()
    for i in order:
        if removed[i]:
            continue
        removed[indices[indptr[i]:indptr[i + 1]]] = True
    return ~removed


def _csr(i: np.ndarray, j: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric adjacency of the pairs (i, j) in CSR form."""
    a = np.concatenate([i, j]).astype(np.int64)
    b = np.concatenate([j, i]).astype(np.int64)
    order = np.argsort(a, kind="stable")
    indptr = np.r_[0, np.cumsum(np.bincount(a, minlength=n))].astype(np.int64)
    return indptr, b[order]


# --------------------------------------------------------------------------------------------
# Corners
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _CornerSet:
    a: np.ndarray        # line ids
    b: np.ndarray
    vertex: np.ndarray   # (K, 2)
    belief: np.ndarray
    side_a: np.ndarray   # side (+-1) of a holding b's far end
    side_b: np.ndarray
    end_a: np.ndarray    # end of a at the vertex (0: p1, the arm runs towards p2; 1: p2)
    end_b: np.ndarray
    gap_a: np.ndarray    # signed gap: > 0 when the vertex lies beyond a's end
    gap_b: np.ndarray

    def take(self, m: np.ndarray) -> "_CornerSet":
        return _CornerSet(*(getattr(self, f)[m] for f in self.__dataclass_fields__))


def _arms(t: np.ndarray, length: np.ndarray, prm: ShapeParams):
    """The arm(s) a line offers to a corner whose vertex lies at parameter ``t`` along it.

    A line whose nearer end is within ``corner_gap_px`` of the vertex (beyond the end: a gap;
    before it: an overshoot) offers one arm, itself, with the paper's gap belief. A line that
    the vertex cuts farther inside (a T-junction) offers both pieces as arms, with belief
    ``corner_t_belief``. Returns ``(valid, end, far, bel, signed)``, each (2, n), and ``stem``
    (n,), whether the line offers a single arm (its end is at the vertex): slot 0 the
    single arm or the piece towards p2, slot 1 the piece towards p1. ``end`` is the end of the
    line at the vertex's side of the arm (0: the arm extends towards p2); ``far`` the arm's
    reach from the vertex; ``signed`` the signed gap (> 0 when the vertex lies beyond the end).
    """
    d0 = np.abs(t) * length        # vertex to p1
    d1 = np.abs(1.0 - t) * length  # vertex to p2
    near = np.minimum(d0, d1)
    gcap = prm.corner_gap_px
    stem = near <= gcap
    split = ~stem & (t > 0) & (t < 1) & (prm.corner_t_belief > 0)
    near_end = (d1 < d0).astype(np.int8)
    far_stem = np.maximum(d0, d1)
    with np.errstate(divide="ignore", invalid="ignore"):
        bel_stem = 1.0 - near / np.minimum(far_stem, gcap)
    signed = np.where(near_end == 0, -t, t - 1.0) * length
    tb = prm.corner_t_belief
    valid = np.stack([stem | split, split])
    end = np.stack([np.where(stem, near_end, 0), np.ones_like(near_end)]).astype(np.int8)
    far = np.stack([np.where(stem, far_stem, d1), d0])
    bel = np.stack([np.where(stem, bel_stem, tb), np.full_like(d0, tb)])
    sg = np.stack([np.where(stem, signed, -d0), -d1])
    return valid, end, far, bel, sg, stem


@numba.njit(cache=True, nogil=True)
def _corners_nb(a, b, p1, p2, u, nrm, length, sin_min, reach, gcap, min_side, bel_min):
    # pragma: no cover - compiled; checked against _corners_py
    # _corners_py without T-junction arms (both lines end near the vertex), one pass over the
    # candidate pairs with the same arithmetic. Returns the kept pairs' index and fields.
    m = len(a)
    keep = np.empty(m, np.int64)
    P = np.empty((m, 2))
    bel = np.empty(m, np.float32)
    sa = np.empty(m, np.int8)
    sb = np.empty(m, np.int8)
    ea = np.empty(m, np.int8)
    eb = np.empty(m, np.int8)
    ga = np.empty(m)
    gb = np.empty(m)
    k = 0
    for i in range(m):
        x = a[i]
        y = b[i]
        cr = u[x, 0] * u[y, 1] - u[x, 1] * u[y, 0]
        if not abs(cr) >= sin_min:
            continue
        wx = p1[y, 0] - p1[x, 0]
        wy = p1[y, 1] - p1[x, 1]
        la = length[x]
        lb = length[y]
        t = (wx * u[y, 1] - wy * u[y, 0]) / cr / la
        s = (wx * u[x, 1] - wy * u[x, 0]) / cr / lb
        if not (min(abs(t), abs(1.0 - t)) * la <= reach
                and min(abs(s), abs(1.0 - s)) * lb <= reach):
            continue
        # arms (_arms): both lines must end within gcap of the vertex (stems)
        d0a = abs(t) * la
        d1a = abs(1.0 - t) * la
        d0b = abs(s) * lb
        d1b = abs(1.0 - s) * lb
        na = min(d0a, d1a)
        nb = min(d0b, d1b)
        if not (na <= gcap and nb <= gcap):
            continue
        fa = max(d0a, d1a)
        fb = max(d0b, d1b)
        ba = 1.0 - na / min(fa, gcap)
        bb = 1.0 - nb / min(fb, gcap)
        v = min(ba, bb)
        if not (fa > min_side and fb > min_side):
            v = 0.0
        if v != v:
            v = 0.0
        v = min(max(v, 0.0), 1.0)
        if not v > bel_min:
            continue
        px = p1[x, 0] + (t * la) * u[x, 0]
        py = p1[x, 1] + (t * la) * u[x, 1]
        end_a = 1 if d1a < d0a else 0
        end_b = 1 if d1b < d0b else 0
        # far ends: the arm reaches from the vertex towards p2 (end 0) or p1 (end 1)
        fax = p2[x, 0] if end_a == 0 else p1[x, 0]
        fay = p2[x, 1] if end_a == 0 else p1[x, 1]
        fbx = p2[y, 0] if end_b == 0 else p1[y, 0]
        fby = p2[y, 1] if end_b == 0 else p1[y, 1]
        side_a = np.sign(nrm[x, 0] * (fbx - px) + nrm[x, 1] * (fby - py))
        side_b = np.sign(nrm[y, 0] * (fax - px) + nrm[y, 1] * (fay - py))
        if side_a == 0 or side_b == 0:
            continue
        keep[k] = i
        P[k, 0] = px
        P[k, 1] = py
        bel[k] = v
        sa[k] = int(side_a)
        sb[k] = int(side_b)
        ea[k] = end_a
        eb[k] = end_b
        ga[k] = (-t if end_a == 0 else t - 1.0) * la
        gb[k] = (-s if end_b == 0 else s - 1.0) * lb
        k += 1
    return (keep[:k], P[:k], bel[:k], sa[:k], sb[:k], ea[:k], eb[:k], ga[:k], gb[:k])


def _corners(L: _Lines, a: np.ndarray, b: np.ndarray, prm: ShapeParams) -> _CornerSet:
    """The paper's corner beliefs for candidate line pairs, angle-gated and thresholded (a
    compiled pass without T-junction arms, the default; :func:`_corners_py` with them)."""
    if prm.corner_t_belief > prm.corner_belief_min:
        return _corners_py(L, a, b, prm)
    a = np.asarray(a, np.int64)
    b = np.asarray(b, np.int64)
    k, P, bel, sa, sb, ea, eb, ga, gb = _corners_nb(
        a, b, L.p1, L.p2, L.u, L.n, L.length,
        math.sin(math.radians(prm.corner_min_angle_deg)),
        (1.0 - prm.corner_belief_min) * prm.corner_gap_px, float(prm.corner_gap_px),
        float(prm.corner_min_side_px), float(prm.corner_belief_min))
    return _CornerSet(a[k], b[k], P, bel, sa, sb, ea, eb, ga, gb)


def _gap_corners(L: _Lines, ev: "_Evidence", prm: ShapeParams) -> _CornerSet:
    """Corners whose gaps the edges bridge (beyond the paper).

    A roof side's line stops where its chain breaks (a roof fixture's shadow, a parapet's
    twin edge taking over), often 16-32 px short of the corner: the paper's gap belief
    ``1 - gap / min(reach, corner_gap_px)`` is then at most 0.5 and no corner forms, so no
    U-shape and no parallelogram either. :func:`_gap_evidence` raises the corners of
    U-shapes that exist; here the pairs of lines of at least ``corner_gap_min_line_px`` whose
    nearer ends both lie within ``corner_gap_px`` of their intersection, beyond the ends (a
    gap, not an overshoot), get the same gap belief with the part of the gap that an edge
    parallel to the line crosses counted as line (support below ``corner_gap_support_min``
    counts as none). Those above ``corner_belief_min`` that the paper's belief leaves out are
    returned."""
    gcap = float(prm.corner_gap_px)
    sin_min = math.sin(math.radians(prm.corner_min_angle_deg))
    # Only the long lines' end points are paired (the short ones are mostly cars, stalls and
    # markings, and they are most of the end points).
    long = L.valid & (L.length >= prm.corner_gap_min_line_px)
    a, b = _endpoint_line_pairs(replace(L, valid=long), 2.0 * gcap, prm.corner_neighbours,
                                sin_min, gcap)
    a, b = a.astype(np.int64), b.astype(np.int64)
    k, P, bel, sa, sb, ea, eb, ga, gb = _corners_nb(
        a, b, L.p1, L.p2, L.u, L.n, L.length, sin_min, gcap, gcap,
        float(prm.corner_min_side_px), 0.0)
    # Not corners already, and no overshoot (an arm running on past the vertex is no gap).
    # (The kernel keeps only beliefs above 0: both arms reach lenTh from the vertex.)
    m = (bel <= prm.corner_belief_min) & (ga > -1.0) & (gb > -1.0)
    C = _CornerSet(a[k], b[k], P, bel, sa, sb, ea, eb, ga, gb).take(m)
    if len(C.belief) == 0:
        return C
    out = [_bridged_gap_belief(L, ln, end, g, np.maximum(g, 0.0), C.vertex, g > 3.0, ev, prm)
           for ln, end, g in ((C.a, C.end_a, C.gap_a), (C.b, C.end_b, C.gap_b))]
    new = np.clip(np.nan_to_num(np.minimum(*out)), 0.0, 1.0).astype(np.float32)
    keep = new > prm.corner_belief_min
    C = C.take(keep)
    return _CornerSet(*(new[keep] if f == "belief" else getattr(C, f)
                        for f in C.__dataclass_fields__))


def _corners_py(L: _Lines, a: np.ndarray, b: np.ndarray, prm: ShapeParams) -> _CornerSet:
    """The paper's corner beliefs for candidate line pairs, angle-gated and thresholded."""
    sin_min = math.sin(math.radians(prm.corner_min_angle_deg))
    cr = _cross(L.u[a], L.u[b])  # sin of the angle between the lines
    ok = np.abs(cr) >= sin_min
    a, b, cr = a[ok], b[ok], cr[ok]
    w = L.p1[b] - L.p1[a]
    # P = p1a + t * da = p1b + s * db (t, s in units of the full segment)
    t = _cross(w, L.u[b]) / cr / L.length[a]
    s = _cross(w, L.u[a]) / cr / L.length[b]
    if prm.corner_t_belief <= prm.corner_belief_min:
        # Without T-junction arms a corner's belief exceeds corner_belief_min only if both
        # lines end within (1 - corner_belief_min) * corner_gap_px of the vertex: the other
        # pairs (most of them in clutter) are left out before the arms are worked out.
        reach = (1.0 - prm.corner_belief_min) * prm.corner_gap_px
        near_a = np.minimum(np.abs(t), np.abs(1.0 - t)) * L.length[a]
        near_b = np.minimum(np.abs(s), np.abs(1.0 - s)) * L.length[b]
        ok = (near_a <= reach) & (near_b <= reach)
        a, b, t, s = a[ok], b[ok], t[ok], s[ok]
    P = L.p1[a] + (t * L.length[a])[:, None] * L.u[a]
    va, ea, fa, ba, ga, stem_a = _arms(t, L.length[a], prm)
    vb, eb, fb, bb, gb, stem_b = _arms(s, L.length[b], prm)
    parts = []
    for i, j in ((0, 0), (1, 0), (0, 1)):  # (1, 1) would need two split lines: an X, not a corner
        m = np.flatnonzero(va[i] & vb[j] & (stem_a | stem_b))
        bel = np.minimum(ba[i, m], bb[j, m])
        bel = np.where((fa[i, m] > prm.corner_min_side_px) & (fb[j, m] > prm.corner_min_side_px),
                       bel, 0.0)
        bel = np.clip(np.nan_to_num(bel, nan=0.0), 0.0, 1.0)
        k = bel > prm.corner_belief_min
        m = m[k]
        parts.append((m, bel[k], ea[i, m], eb[j, m], ga[i, m], gb[j, m]))
    m = np.concatenate([p[0] for p in parts])
    bel = np.concatenate([p[1] for p in parts])
    end_a = np.concatenate([p[2] for p in parts])
    end_b = np.concatenate([p[3] for p in parts])
    sg_a = np.concatenate([p[4] for p in parts])
    sg_b = np.concatenate([p[5] for p in parts])
    a, b, P = a[m], b[m], P[m]
    # The arm reaches from the vertex towards p2 (end 0) or p1 (end 1).
    far_pt_a = np.where((end_a == 0)[:, None], L.p2[a], L.p1[a])
    far_pt_b = np.where((end_b == 0)[:, None], L.p2[b], L.p1[b])
    side_a = np.sign(_dot(L.n[a], far_pt_b - P)).astype(np.int8)
    side_b = np.sign(_dot(L.n[b], far_pt_a - P)).astype(np.int8)
    keep = (side_a != 0) & (side_b != 0)
    cs = _CornerSet(a, b, P, bel.astype(np.float32), side_a, side_b, end_a, end_b, sg_a, sg_b)
    return cs.take(keep)


@numba.njit(cache=True, nogil=True)
def _block_off_nb(order, gkey, line, end, other, sg, corner, vertex, p1, p2, u, d, tol,
                  sin_min, K, rep):  # pragma: no cover - compiled; checked against _block_off_py
    # Entries sorted by group key (order); within each group every ordered pair (i, j): the
    # other line of i crossing the bridge of j blocks j's corner (the arithmetic of
    # _block_off_py, pair by pair).
    blocked = np.zeros(K, np.bool_)
    n = len(order)
    s = 0
    while s < n:
        e = s
        while e < n and gkey[order[e]] == gkey[order[s]]:
            e += 1
        for jj in range(s, e):
            j = order[jj]
            if not sg[j] > tol or blocked[corner[j]]:
                continue
            a = line[j]
            sgn = -1.0 if end[j] == 0 else 1.0  # outward at a's end
            ox = sgn * u[a, 0]
            oy = sgn * u[a, 1]
            ex = p1[a, 0] if end[j] == 0 else p2[a, 0]
            ey = p1[a, 1] if end[j] == 0 else p2[a, 1]
            q1x = ex - tol * ox
            q1y = ey - tol * oy
            qdx = (vertex[corner[j], 0] - tol * ox) - q1x
            qdy = (vertex[corner[j], 1] - tol * oy) - q1y
            for ii in range(s, e):
                i = order[ii]
                if i == j or rep[other[i]] == rep[other[j]]:
                    continue
                b = other[i]
                b1x = p1[b, 0] - tol * u[b, 0]
                b1y = p1[b, 1] - tol * u[b, 1]
                bdx = d[b, 0] + 2 * tol * u[b, 0]
                bdy = d[b, 1] + 2 * tol * u[b, 1]
                d1x = b1x - q1x
                d1y = b1y - q1y
                den = qdx * bdy - qdy * bdx
                if den == 0.0:
                    continue
                lam = (d1x * bdy - d1y * bdx) / den
                mu = (d1x * qdy - d1y * qdx) / den
                sn = abs(den) / (math.hypot(qdx, qdy) * math.hypot(bdx, bdy))
                if lam >= 0 and lam <= 1 and mu >= 0 and mu <= 1 and sn >= sin_min:
                    blocked[corner[j]] = True
                    break
        s = e
    return blocked


def _end_groups(C: _CornerSet):
    """One entry per (corner, line): the line, its end at the corner, the other line, the key
    ``2 line + end`` and the entries' stable order by it (block-off and twin sides)."""
    line = np.concatenate([C.a, C.b]).astype(np.int64)
    end = np.concatenate([C.end_a, C.end_b])
    gkey = 2 * line + end
    return line, end, np.concatenate([C.b, C.a]).astype(np.int64), gkey, \
        np.argsort(gkey, kind="stable")


def _block_off(L: _Lines, C: _CornerSet, prm: ShapeParams,
               rep: np.ndarray | None = None, groups=None) -> np.ndarray:
    """:func:`_block_off_py` in one compiled pass over the pairs of corners sharing a line end.
    With ``rep`` (:func:`_twin_sides`), twin lines do not block each other's corners;
    ``groups``: :func:`_end_groups` of C when already at hand."""
    K = len(C.belief)
    if K < 2:
        return np.zeros(K, bool)
    if rep is None:
        rep = np.arange(len(L), dtype=np.int64)
    line, end, other, gkey, order = _end_groups(C) if groups is None else groups
    return _block_off_nb(order, gkey, line, end, other,
                         np.concatenate([C.gap_a, C.gap_b]),
                         np.concatenate([np.arange(K), np.arange(K)]), C.vertex, L.p1, L.p2,
                         L.u, L.d, float(prm.block_tolerance_px),
                         math.sin(math.radians(prm.corner_min_angle_deg)), K,
                         np.asarray(rep, np.int64))


def _block_off_py(L: _Lines, C: _CornerSet, prm: ShapeParams,
                  rep: np.ndarray | None = None) -> np.ndarray:
    """Block-off rule: True for corners (a, c) whose bridged gap is crossed by a line b that
    forms a corner with a at the same end of a (paper: "both a, b and a, c can form a corner
    structure, but b blocks a and c").

    A corner bridges a gap along a when its vertex lies beyond a's end by more than
    ``block_tolerance_px``; b blocks it when b (extended by that tolerance at both ends) crosses
    the bridge from a's end to the vertex, stopping that tolerance short of the vertex. Only
    pairs of corners sharing a line end are examined (small groups), so the work stays linear.
    """
    tol = prm.block_tolerance_px
    K = len(C.belief)
    blocked = np.zeros(K, bool)
    if K < 2:
        return blocked
    # One entry per (corner, line): the line, its end at the corner, the other line, the gap.
    line = np.concatenate([C.a, C.b])
    end = np.concatenate([C.end_a, C.end_b])
    other = np.concatenate([C.b, C.a])
    sg = np.concatenate([C.gap_a, C.gap_b])
    corner = np.concatenate([np.arange(K), np.arange(K)])
    i, j = _pairs_within_groups(2 * line.astype(np.int64) + end)
    # Test both directions: the other line of entry `i` against the bridge of entry `j`.
    i, j = np.r_[i, j], np.r_[j, i]
    g = other if rep is None else np.asarray(rep)[other]
    ok = (sg[j] > tol) & (g[i] != g[j])
    i, j = i[ok], j[ok]
    if len(i) == 0:
        return blocked
    a = line[j]
    out = np.where((end[j] == 0)[:, None], -L.u[a], L.u[a])  # outward at a's end
    E = np.where((end[j] == 0)[:, None], L.p1[a], L.p2[a])
    q1 = E - tol * out
    qd = (C.vertex[corner[j]] - tol * out) - q1
    b = other[i]
    b1 = L.p1[b] - tol * L.u[b]
    bd = L.d[b] + 2 * tol * L.u[b]
    d1 = b1 - q1
    den = _cross(qd, bd)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = _cross(d1, bd) / den
        mu = _cross(d1, qd) / den
        # ... at a real angle (a collinear piece of the same side is not a blocker).
        sin = np.abs(den) / (np.hypot(qd[:, 0], qd[:, 1]) * np.hypot(bd[:, 0], bd[:, 1]))
    hit = (lam >= 0) & (lam <= 1) & (mu >= 0) & (mu <= 1)
    hit &= sin >= math.sin(math.radians(prm.corner_min_angle_deg))
    blocked[corner[j[hit]]] = True
    return blocked


# --------------------------------------------------------------------------------------------
# U-shapes and parallelograms
# --------------------------------------------------------------------------------------------


def _on_named_lines(L: _Lines, V: np.ndarray, lines: np.ndarray, closed: bool) -> np.ndarray:
    """Vertices moved onto the lines they are named by, where they are not (corners found on a
    twin of a side's line lie 1-4 px off it). Closed: vertex k is the intersection of sides
    k - 1 and k (``lines`` (P, 4)); else (P, 2) vertices of a chain whose vertex 1 is the
    intersection of ``lines[:, 0]`` and ``lines[:, 1]`` (vertex 0 is left as it is)."""
    if len(V) == 0:
        return V
    if closed:
        x, y = np.roll(lines, 1, axis=1), lines
    else:
        x, y = lines[:, :1], lines[:, 1:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        W = _intersect_lines(L.p1[x], L.u[x], L.p1[y], L.u[y])
    if closed:
        off = np.isfinite(W).all(axis=-1) & (np.abs(W - V).max(axis=-1) > 1e-6)
        return np.where(off[..., None], W, V)
    W = W[:, 0]
    off = np.isfinite(W).all(axis=-1) & (np.abs(W - V[:, 1]).max(axis=-1) > 1e-6)
    out = V.copy()
    out[off, 1] = W[off]
    return out


def _twin_frames(L: _Lines, rep: np.ndarray | None):
    """``rep`` (identity when None) and, per line, whether its canonical normal and its
    direction point against its representative's. Given such a triple, returns it."""
    if isinstance(rep, tuple):
        return rep
    n = len(L)
    nflip = np.zeros(n, bool)
    uflip = np.zeros(n, np.int8)
    if rep is None:
        return np.arange(n, dtype=np.int64), nflip, uflip
    t = np.flatnonzero(rep != np.arange(n))
    nflip[t] = _dot(L.n[t], L.n[rep[t]]) < 0
    uflip[t] = _dot(L.u[t], L.u[rep[t]]) < 0
    return rep, nflip, uflip


@numba.njit(cache=True, nogil=True)
def _twin_pairs_nb(order, gkey, other, p1, p2, u, nrm, length, cos_max, tol, min_overlap,
                   min_len):  # pragma: no cover - compiled; checked against _twin_pairs_py
    # The twin test of _twin_pairs_py for the pairs of entries within each run of equal gkey
    # (entries sorted by order), one pass; a pair may be reported more than once.
    n = len(order)
    cap = 1024
    ox = np.empty(cap, np.int64)
    oy = np.empty(cap, np.int64)
    k = 0
    s0 = 0
    while s0 < n:
        e0 = s0
        while e0 < n and gkey[order[e0]] == gkey[order[s0]]:
            e0 += 1
        for qa in range(s0, e0):
            x = other[order[qa]]
            if length[x] < min_len:
                continue
            for qb in range(qa + 1, e0):
                y = other[order[qb]]
                if x == y or length[y] < min_len:
                    continue
                if _twin_test(x, y, p1, p2, u, nrm, length, cos_max, tol, min_overlap):
                    if k == cap:
                        cap *= 2
                        ox2 = np.empty(cap, np.int64)
                        oy2 = np.empty(cap, np.int64)
                        ox2[:k] = ox[:k]
                        oy2[:k] = oy[:k]
                        ox, oy = ox2, oy2
                    ox[k] = x
                    oy[k] = y
                    k += 1
        s0 = e0
    return ox[:k], oy[:k]


@numba.njit(cache=True, nogil=True)
def _twin_test(x, y, p1, p2, u, nrm, length, cos_max, tol, min_overlap):
    # pragma: no cover - compiled; see _twin_pairs_py
    if True:
        s, g = (x, y) if length[x] <= length[y] else (y, x)
        if abs(u[s, 0] * u[g, 0] + u[s, 1] * u[g, 1]) < cos_max:
            return False
        ax = p1[s, 0] - p1[g, 0]
        ay = p1[s, 1] - p1[g, 1]
        bx = p2[s, 0] - p1[g, 0]
        by = p2[s, 1] - p1[g, 1]
        if abs(ax * nrm[g, 0] + ay * nrm[g, 1]) > tol or abs(bx * nrm[g, 0] + by * nrm[g, 1]) > tol:
            return False
        t1 = ax * u[g, 0] + ay * u[g, 1]
        t2 = bx * u[g, 0] + by * u[g, 1]
        ov = min(max(t1, t2), length[g]) - max(min(t1, t2), 0.0)
        return ov >= min_overlap * length[s]
    return False


def _twin_pairs_py(L: _Lines, i, j, other, prm: ShapeParams):
    """Reference for :func:`_twin_pairs_nb` (numpy): the pairs (other[i], other[j]) that are
    twins -- distinct lines of at least ``twin_min_length_px``, within ``twin_max_angle_deg``,
    the shorter's ends within ``twin_distance_px`` of the longer's line, overlapping along it
    by ``twin_min_overlap`` of the shorter."""
    x, y = other[i], other[j]
    ok = (x != y) & (L.length[x] >= prm.twin_min_length_px) & \
        (L.length[y] >= prm.twin_min_length_px)
    s = np.where(L.length[x] <= L.length[y], x, y)
    g = np.where(L.length[x] <= L.length[y], y, x)
    ok &= np.abs(_dot(L.u[s], L.u[g])) >= math.cos(math.radians(prm.twin_max_angle_deg))
    tol = prm.twin_distance_px
    ok &= np.abs(_dot(L.p1[s] - L.p1[g], L.n[g])) <= tol
    ok &= np.abs(_dot(L.p2[s] - L.p1[g], L.n[g])) <= tol
    t1, t2 = _dot(L.p1[s] - L.p1[g], L.u[g]), _dot(L.p2[s] - L.p1[g], L.u[g])
    ov = np.minimum(np.maximum(t1, t2), L.length[g]) - np.maximum(np.minimum(t1, t2), 0.0)
    ok &= ov >= prm.twin_min_overlap * L.length[s]
    return x[ok], y[ok]


def _twin_sides(L: _Lines, C: _CornerSet, prm: ShapeParams,
                groups=None) -> np.ndarray | None:
    """Twin lines: one side seen as two near-parallel lines 1-4 px apart (the inner and the
    outer edge of a light parapet, extracted in turn), so that a roof's corners lie on
    different lines of one side and no U-shape forms. Candidates are the lines forming a
    corner at the same end of one line (pairs within small groups, as for block-off), tested
    by :func:`_twin_pairs_nb`. Returns, per line, the longest line of its twin group (the
    connected components of the twin pairs; the line itself outside any), or None when there
    are no twins. ``groups``: :func:`_end_groups` of C when already at hand."""
    K = len(C.belief)
    if K < 2 or prm.twin_distance_px <= 0:
        return None
    n = len(L)
    _, _, other, gkey, order = _end_groups(C) if groups is None else groups
    x, y = _twin_pairs_nb(order, gkey, other, L.p1, L.p2, L.u, L.n, L.length,
                          math.cos(math.radians(prm.twin_max_angle_deg)),
                          float(prm.twin_distance_px), float(prm.twin_min_overlap),
                          float(prm.twin_min_length_px))
    if len(x) == 0:
        return None
    # Groups: connected components of the twin pairs, on the lines in them only.
    node, inv = np.unique(np.r_[x, y], return_inverse=True)
    m = len(node)
    _, lab = connected_components(
        coo_matrix((np.ones(len(x)), (inv[:len(x)], inv[len(x):])), shape=(m, m)),
        directed=False)
    # The representative of a group: its longest line (ties: the lowest id; node is sorted).
    order = np.lexsort((-L.length[node], lab))
    first = np.r_[True, lab[order][1:] != lab[order][:-1]]
    head = np.empty(lab.max() + 1, np.int64)
    head[lab[order][first]] = node[order[first]]
    rep = np.arange(n, dtype=np.int64)
    rep[node] = head[lab]
    return rep


def _bridged_gap_belief(L: _Lines, ln, end, g, n, vertex, sample, ev: "_Evidence",
                        prm: ShapeParams) -> np.ndarray:
    """One arm's gap belief with the edge evidence of its gap: ``1 - n (1 - support) /
    min(reach, corner_gap_px)``, ``n`` the gap counted, the support of the segment from the
    line's end ``end`` to ``vertex`` sampled where ``sample`` (below ``corner_gap_support_min``
    it counts as none). Shared by :func:`_gap_evidence` and :func:`_gap_corners`."""
    E = np.where((end == 0)[:, None], L.p1[ln], L.p2[ln])
    far = L.length[ln] + g  # vertex beyond the end (g > 0) or before it (g < 0)
    sup = np.zeros(len(ln))
    m = np.flatnonzero(sample)
    if len(m):
        floor = np.nextafter(prm.corner_gap_support_min, -np.inf)
        sup[m] = ev.support_above(E[m], vertex[m], floor, trim=1.0)
    sup = np.where(np.nan_to_num(sup) >= prm.corner_gap_support_min, sup, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 - n * (1.0 - np.nan_to_num(sup)) / np.minimum(far, prm.corner_gap_px)


def _gap_evidence(L: _Lines, C: _CornerSet, U: "_USet", ev: "_Evidence", prm: ShapeParams):
    """Corner beliefs with the edge evidence of their gaps: the part of a line's gap (its end
    to the vertex) crossed by an edge parallel to the line counts as line, so the gap belief
    is ``1 - unsupported gap / min(reach, corner_gap_px)`` (the paper's, with the line
    extended along its edge: lines stop short of corners where the chain breaks, not where
    the edge does). Only the corners of the U-shapes ``U`` (those not closed) that keep them
    from complementation (belief at most ``complement_belief_min``) are looked at, and a gap's
    support is sampled only until it cannot reach ``corner_gap_support_min`` (below it, it
    counts as none). Returns the corners and the U-shapes with their beliefs updated."""
    short = np.minimum(np.minimum(L.length[U.base], L.length[U.arm_a]), L.length[U.arm_c])
    low = np.flatnonzero((U.belief <= prm.complement_belief_min)
                         & (short >= prm.corner_gap_min_line_px))
    k = _unique_int(np.r_[U.k_a[low], U.k_c[low]].astype(np.int64))
    k = k[C.belief[k] <= prm.complement_belief_min]
    if len(k) == 0:
        return C, U
    gcap = prm.corner_gap_px
    bel = []
    for ln, end, g in ((C.a[k], C.end_a[k], C.gap_a[k]), (C.b[k], C.end_b[k], C.gap_b[k])):
        n = np.abs(g)
        far = L.length[ln] + g  # vertex beyond the end (g > 0) or before it (g < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            term = 1.0 - n / np.minimum(far, gcap)
        # Only a gap whose own belief keeps the corner from complementation is sampled.
        sample = (g > 3.0) & ~(term > prm.complement_belief_min)
        bel.append(_bridged_gap_belief(L, ln, end, g, n, C.vertex[k], sample, ev, prm))
    new = np.clip(np.nan_to_num(np.minimum(*bel)), 0.0, 1.0)
    b = C.belief.copy()
    b[k] = np.maximum(b[k], new.astype(np.float32))
    C = _CornerSet(*(b if f == "belief" else getattr(C, f) for f in C.__dataclass_fields__))
    # The U-shapes' beliefs, min(corners, parallel), with the raised corners.
    par = _parallel_belief(L, U.arm_a[low], U.side_a[low], U.arm_c[low], U.side_c[low],
                           prm.parallel_max_angle_deg)
    ub = U.belief.copy()
    ub[low] = np.minimum(np.minimum(b[U.k_a[low]], b[U.k_c[low]]), par)
    return C, _USet(*(ub if f == "belief" else getattr(U, f) for f in U.__dataclass_fields__))


def _parallel_belief(L: _Lines, a, side_a, c, side_c, max_angle_deg: float) -> np.ndarray:
    """Paper: 1 - angle(a, c) / Angle if a is on c's side_c and c on a's side_a, else 0."""
    on_c = np.sign(_dot(L.n[c], L.mid[a] - L.p1[c])) == side_c
    on_a = np.sign(_dot(L.n[a], L.mid[c] - L.p1[a])) == side_a
    cosang = np.clip(np.abs(_dot(L.u[a], L.u[c])), 0.0, 1.0)
    ang = np.degrees(np.arccos(cosang))
    bel = 1.0 - ang / max_angle_deg
    return np.where(on_c & on_a & (ang < max_angle_deg), bel, 0.0)


@dataclass(frozen=True)
class _USet:
    base: np.ndarray
    side_base: np.ndarray
    arm_a: np.ndarray
    side_a: np.ndarray
    end_a: np.ndarray     # end of arm a at its corner with the base
    arm_c: np.ndarray
    side_c: np.ndarray
    end_c: np.ndarray
    k_a: np.ndarray       # corner index (arm a, base)
    k_c: np.ndarray       # corner index (arm c, base)
    belief: np.ndarray

    def take(self, m) -> "_USet":
        return _USet(*(getattr(self, f)[m] for f in self.__dataclass_fields__))


def _u_shapes(L: _Lines, C: _CornerSet, prm: ShapeParams, floor: float,
              rep: np.ndarray | None = None) -> _USet:
    """U-shapes: pairs of corners sharing a part, at opposite ends of the shared line. With
    ``rep`` (:func:`_twin_sides`) a part is a side of a twin group: the two corners may lie on
    different lines of one group (the U-shape's base is the end-0 corner's line)."""
    K = len(C.belief)
    R, nflip, uflip = _twin_frames(L, rep)
    # One entry per (corner, line): the line, its side and end, and the other line's part.
    line = np.concatenate([C.a, C.b])
    side = np.concatenate([C.side_a, C.side_b])
    end = np.concatenate([C.end_a, C.end_b])
    other = np.concatenate([C.b, C.a])
    oside = np.concatenate([C.side_b, C.side_a])
    oend = np.concatenate([C.end_b, C.end_a])
    corner = np.concatenate([np.arange(K), np.arange(K)])
    # Sides and ends in the frame of the line's group representative (the line itself
    # without twins): canonical normals and directions of twins may point opposite ways.
    gl, go = R[line], R[other]
    sidec = np.where(nflip[line], -side, side)
    osidec = np.where(nflip[other], -oside, oside)
    endc = end ^ uflip[line]
    part = 2 * gl.astype(np.int64) + (sidec > 0)
    i, j = _pairs_within_groups(part)
    ok = (endc[i] != endc[j]) & (go[i] != go[j])
    i, j = i[ok], j[ok]
    # The base runs from the vertex of its end-0 corner towards p2, to the end-1 corner's vertex.
    i, j = np.where(endc[i] == 0, i, j), np.where(endc[i] == 0, j, i)
    run = _dot(C.vertex[corner[j]] - C.vertex[corner[i]], L.u[gl[i]])
    ok = run > prm.corner_min_side_px
    i, j = i[ok], j[ok]
    # Order the arms by part id so that U-shapes with the same arms share one key.
    pi = 2 * go[i].astype(np.int64) + (osidec[i] > 0)
    pj = 2 * go[j].astype(np.int64) + (osidec[j] > 0)
    sw = pi > pj
    i, j = np.where(sw, j, i), np.where(sw, i, j)
    par = _parallel_belief(L, other[i], oside[i], other[j], oside[j], prm.parallel_max_angle_deg)
    bel = np.minimum(np.minimum(C.belief[corner[i]], C.belief[corner[j]]), par)
    U = _USet(line[i], side[i], other[i], oside[i], oend[i], other[j], oside[j], oend[j],
              corner[i], corner[j], bel.astype(np.float32))
    keep = bel > floor
    if rep is not None and keep.any():
        # Twins give the same U-shape through each of their base's lines (vertices 1-4 px
        # apart): one per base part (twin group) and arm lines, the most believed. Only bases
        # in a twin group can repeat. (Arms of different lines stay apart: which one reaches
        # farther decides the complement.)
        size = np.bincount(R, minlength=len(L))
        k = np.flatnonzero(keep & (size[gl[i]] > 1))
        if len(k):
            pb = part[i[k]]
            lo, hi = other[i[k]], other[j[k]]
            o = np.lexsort((-bel[k], hi, lo, pb))
            dup = np.r_[False, (np.diff(pb[o]) == 0) & (np.diff(lo[o]) == 0)
                        & (np.diff(hi[o]) == 0)]
            keep[k[o][dup]] = False
    return U.take(keep)


def _close(L: _Lines, C: _CornerSet, U: _USet, prm: ShapeParams,
           rep: np.ndarray | None = None):
    """Pairs of U-shapes with the same arm parts and different bases: closed parallelograms
    (parts of twin groups with ``rep``, as in :func:`_u_shapes`)."""
    N2 = 2 * len(L)
    R, nflip, uflip = _twin_frames(L, rep)
    pa = 2 * R[U.arm_a].astype(np.int64) + (np.where(nflip[U.arm_a], -U.side_a, U.side_a) > 0)
    pc = 2 * R[U.arm_c].astype(np.int64) + (np.where(nflip[U.arm_c], -U.side_c, U.side_c) > 0)
    i, j = _pairs_within_groups(pa * N2 + pc)
    ea, ec = U.end_a ^ uflip[U.arm_a], U.end_c ^ uflip[U.arm_c]
    ok = (R[U.base[i]] != R[U.base[j]]) & (ea[i] != ea[j]) & (ec[i] != ec[j])
    i, j = i[ok], j[ok]
    # Along each arm, the base at the arm's end 0 must come before the one at its end 1.
    for arm, k, e in ((U.arm_a, U.k_a, U.end_a), (U.arm_c, U.k_c, U.end_c)):
        d = _dot(C.vertex[k[j]] - C.vertex[k[i]], L.u[arm[i]])
        ok = np.where(e[i] == 0, d, -d) > prm.corner_min_side_px
        i, j = i[ok], j[ok]
    par = _parallel_belief(L, U.base[i], U.side_base[i], U.base[j], U.side_base[j],
                           prm.parallel_max_angle_deg)
    bel = np.minimum(np.minimum(U.belief[i], U.belief[j]), par)
    ok = bel > prm.parallelogram_belief_min
    i, j, bel = i[ok], j[ok], bel[ok]
    used = np.zeros(len(U.belief), bool)
    if rep is None:
        used[i] = used[j] = True
    else:
        # A closure through twins (arms of different lines) uses up a U-shape only if the
        # U-shape's arms end at the closure's far base (within corner_gap_px): arms reaching
        # farther (a structure on the roof whose sides are collinear pieces of the roof's)
        # still make the complemented parallelogram of the whole.
        same = (U.arm_a[i] == U.arm_a[j]) & (U.arm_c[i] == U.arm_c[j])
        for x, y in ((i, j), (j, i)):
            far_x = np.maximum(_arm_overshoot(L, U, x, U.base[y], U.base[x]),
                               _arm_overshoot(L, U, x, U.base[y], U.base[x], arm="c"))
            used[x[same | (far_x <= prm.corner_gap_px)]] = True
    # Cycle a -> b -> c -> d with b = base of U_i, d = base of U_j.
    V = np.stack([C.vertex[U.k_a[i]], C.vertex[U.k_c[i]], C.vertex[U.k_c[j]], C.vertex[U.k_a[j]]],
                 axis=1)
    lines = np.stack([U.base[i], U.arm_c[i], U.base[j], U.arm_a[i]], axis=1).astype(np.int64)
    if rep is not None:
        # Through twins a corner may lie on a twin of the line the side is named by.
        on = lambda k, ln: (C.a[k] == ln) | (C.b[k] == ln)  # noqa: E731
        off = ~((U.arm_a[i] == U.arm_a[j]) & (U.arm_c[i] == U.arm_c[j])
                & on(U.k_c[i], U.base[i]) & on(U.k_c[j], U.base[j]))
        V[off] = _on_named_lines(L, V[off], lines[off], closed=True)
    # Each parallelogram is found through both pairs of opposite sides: keep one.
    _, first = np.unique(np.sort(lines, axis=1), axis=0, return_index=True)
    first = np.sort(first)
    return V[first], bel[first].astype(np.float32), lines[first], used


def _arm_overshoot(L: _Lines, U: _USet, x: np.ndarray, far_base: np.ndarray,
                   own_base: np.ndarray, arm: str = "a") -> np.ndarray:
    """How far (px) the far end of U-shapes ``x``'s arm a (or c) lies beyond the line
    ``far_base``, away from ``own_base`` (negative: short of it)."""
    ln, e = (U.arm_a[x], U.end_a[x]) if arm == "a" else (U.arm_c[x], U.end_c[x])
    far = np.where((e == 0)[:, None], L.p2[ln], L.p1[ln])
    n = L.n[far_base]
    inward = np.sign(_dot(L.mid[own_base] - L.p1[far_base], n))
    return -inward * _dot(far - L.p1[far_base], n)


def _complement(L: _Lines, C: _CornerSet, U: _USet, prm: ShapeParams, twins: bool = False):
    """Close strong unused U-shapes with a synthetic side parallel to the base at the arm ends
    (``twins``: U-shapes may have their end-1 corner on a twin of the base)."""
    b, sb = U.base, U.side_base.astype(np.float64)
    Va, Vc = C.vertex[U.k_a], C.vertex[U.k_c]
    if twins:
        # The end-1 corner may lie on a twin of the base: the vertex on the base itself.
        off = (C.a[U.k_c] != b) & (C.b[U.k_c] != b)
        Vc = Vc.copy()
        Vc[off] = _on_named_lines(L, np.stack([Va[off], Vc[off]], axis=1),
                                  np.stack([b[off], U.arm_c[off]], axis=1), closed=False)[:, 1]
    far_a = np.where((U.end_a == 0)[:, None], L.p2[U.arm_a], L.p1[U.arm_a])
    far_c = np.where((U.end_c == 0)[:, None], L.p2[U.arm_c], L.p1[U.arm_c])
    nb = L.n[b] * sb[:, None]  # normal of the base pointing into the U
    ha = _dot(nb, far_a - Va)
    hc = _dot(nb, far_c - Vc)
    with np.errstate(divide="ignore", invalid="ignore"):
        agree = np.minimum(ha, hc) / np.maximum(ha, hc)
    # Lines are truncated (occlusion, low contrast, chain breaks) far more often than extended,
    # so the longer arm marks where the shape ends; unequal arms only lower the belief a little.
    h = np.maximum(ha, hc)
    w = prm.complement_agreement_weight
    bel = np.minimum(U.belief, 1.0 - w * (1.0 - np.nan_to_num(agree, nan=0.0)))
    ok = (ha > 0) & (hc > 0) & (bel > prm.complement_belief_min)
    # Where the arms' lines reach distance h from the base's line.
    with np.errstate(divide="ignore", invalid="ignore"):
        Xa = Va + (h / _dot(nb, L.u[U.arm_a]))[:, None] * L.u[U.arm_a]
        Xc = Vc + (h / _dot(nb, L.u[U.arm_c]))[:, None] * L.u[U.arm_c]
    V = np.stack([Xa, Va, Vc, Xc], axis=1)
    lines = np.stack([U.arm_a, b, U.arm_c], axis=1).astype(np.int64)
    return V[ok], bel[ok].astype(np.float32), lines[ok], U.take(ok)


def _completions(source: np.ndarray, lines4: np.ndarray) -> np.ndarray:
    """Which parallelograms are corner completions (:func:`_corner_completions`): complemented
    ones with two synthetic sides."""
    return (source == SOURCE_COMPLEMENTED) & ((lines4 < 0).sum(axis=1) == 2)


def _corner_completions(L: _Lines, C: _CornerSet, ev: "_Evidence", prm: ShapeParams,
                        lines4: np.ndarray | None = None):
    """Parallelograms completed from ONE strong corner (beyond the paper).

    The paper complements U-shapes (three sides). On the bench, roofs whose four sides all
    carry lines were missed because the lines are fragments (a side in 3-6 pieces, ending
    10-30 px short of the corners): corners form at one or two vertices, no line spans a side
    from corner to corner, and no U-shape forms. A horizontal rectangle is imaged as a
    rectangle under the strip camera (the horizontal plane maps by a similarity), so a corner
    within ``lcomp_max_skew_deg`` of a right angle, both lines at least ``lcomp_min_line_px``
    and belief at least ``lcomp_belief_min``, is a roof corner hypothesis: each arm is
    followed from the vertex along its edge evidence (a ray run, gaps up to
    ``facade_gap_px``) up to ``lcomp_reach_px``; the arm ends at the run's end or at its own
    line's far end (both tried), the two synthetic sides are placed at their best support
    within +-``lcomp_search_px`` and must each exceed ``lcomp_side_support``. The belief is
    min(corner belief, both synthetic sides' support). Returns ``(V, belief, lines)`` with V
    ordered (arm a's end, vertex, arm b's end, far vertex) and lines (a, b, -1, -1).
    """
    e3 = np.zeros((0, 4, 2)), np.zeros(0, np.float32), np.zeros((0, 4), np.int64)
    if not prm.lcomp or len(C.belief) == 0:
        return e3
    a, b = C.a, C.b
    ua = np.where((C.end_a == 0)[:, None], L.u[a], -L.u[a])
    ub = np.where((C.end_b == 0)[:, None], L.u[b], -L.u[b])
    sk = math.sin(math.radians(prm.lcomp_max_skew_deg))
    ok = (C.belief >= prm.lcomp_belief_min) & (np.abs(_dot(ua, ub)) <= sk)
    ok &= (L.length[a] >= prm.lcomp_min_line_px) & (L.length[b] >= prm.lcomp_min_line_px)
    if lines4 is not None and len(lines4):
        # Corners already two adjacent sides of a closed or complemented parallelogram: that
        # hypothesis exists (most roof corners on the bench; the work goes to the others).
        l4 = np.asarray(lines4, np.int64).reshape(-1, 4)
        x, y = l4, np.roll(l4, -1, axis=1)
        v = (x >= 0) & (y >= 0)
        key = np.minimum(x, y)[v] * len(L) + np.maximum(x, y)[v]
        ok &= ~np.isin(np.minimum(a, b).astype(np.int64) * len(L) + np.maximum(a, b), key)
    k = np.flatnonzero(ok)
    if len(k) == 0:
        return e3
    P = C.vertex[k]
    ua, ub = ua[k], ub[k]
    fa = np.where((C.end_a[k] == 0)[:, None], L.p2[a[k]], L.p1[a[k]])
    fb = np.where((C.end_b[k] == 0)[:, None], L.p2[b[k]], L.p1[b[k]])
    la0 = _dot(fa - P, ua)
    lb0 = _dot(fb - P, ub)
    n = len(k)
    # The arms beyond their lines' far ends, along the edge evidence (gaps up to facade_gap_px).
    S = np.ascontiguousarray(np.concatenate([fa, fb]))
    R = np.ascontiguousarray(np.concatenate([ua, ub]))
    l0 = np.concatenate([la0, lb0])
    lm = np.maximum(int(prm.lcomp_reach_px) - np.ceil(l0), 1).astype(np.int64)
    c = np.floor(S / 64.0).astype(np.int64)
    o = np.argsort(c[:, 1] * (1 << 20) + c[:, 0], kind="stable")
    end = np.empty(2 * n, np.int64)
    end[o], _ = _ray_runs_nb(ev.gx, ev.gy, np.ascontiguousarray(S[o]),
                             np.ascontiguousarray(R[o]), lm[o], int(ev.band), float(ev.tau),
                             float(ev.cos_min), 1, 0.0, int(prm.facade_gap_px))
    ext = l0 + np.maximum(end, 0)
    la1, lb1 = ext[:n], ext[n:]
    if prm.lcomp_sweep:
        # The run often goes on past the far corner (a neighbour's collinear edge, a shadow)
        # and the line stops short of it: the far side itself, swept outwards from the line's
        # end (as long as the other arm's line), is a third choice per arm.
        st = max(int(ev.band), 1)
        o0 = np.maximum(l0 - prm.lcomp_sweep_back_px, prm.complement_min_side_px) - st
        nst = np.maximum(np.ceil(ext - o0), 0).astype(np.int64) + st
        # An arm whose edge runs into the tile border goes on beyond it (a roof cut by the
        # tile): its far side may lie outside, seen over its far part inside (or not at all),
        # so it is swept as long as the other arm's run instead of its line.
        h, w = ev.shape
        X = np.concatenate([P, P]) + ext[:, None] * R
        edge = np.minimum(np.minimum(X[:, 0], w - 1 - X[:, 0]),
                          np.minimum(X[:, 1], h - 1 - X[:, 1]))
        at_border = edge < prm.lcomp_border_px
        nst[at_border] += int(prm.parallelogram_outside_px)
        Pf = np.concatenate([P, P]) + o0[:, None] * R
        Rb = np.concatenate([ub, ua])
        Qf = Pf + np.where(at_border, np.r_[lb1, la1], np.r_[lb0, la0])[:, None] * Rb
        sw = _sweep_side_nb(ev.gx, ev.gy, np.ascontiguousarray(Pf), np.ascontiguousarray(Qf),
                            np.ascontiguousarray(R), np.ascontiguousarray(R), nst, 2.0,
                            int(ev.band), float(ev.tau), float(ev.cos_min), 8,
                            prm.lcomp_side_support, st)
        ls = np.where(sw > 0, o0 + sw, -1.0)
        la2, lb2 = ls[:n], ls[n:]
        LA = np.stack([la0, la1, la0, la1, la2, la2, la2, la0, la1], axis=1).ravel()
        LB = np.stack([lb0, lb0, lb1, lb1, lb0, lb1, lb2, lb2, lb2], axis=1).ravel()
        nc = 9
    else:
        # Four arm-length combinations per corner (line reach / edge run, per arm).
        LA = np.stack([la0, la1, la0, la1], axis=1).ravel()
        LB = np.stack([lb0, lb0, lb1, lb1], axis=1).ravel()
        nc = 4
    own = np.repeat(np.arange(n), nc)
    q = np.arange(len(LA)) % nc
    good = (LA >= prm.complement_min_side_px) & (LB >= prm.complement_min_side_px)
    slack = 2.0 * prm.lcomp_search_px  # the sides may still move by that much
    good &= np.maximum(LA, LB) - slack <= prm.lcomp_max_aspect * (np.minimum(LA, LB) + slack)
    # the run ended where the line does: the same combination
    good &= ~(np.isin(q, (1, 3)) & np.repeat(la1 - la0 < 1.0, nc))
    good &= ~(np.isin(q, (2, 3)) & np.repeat(lb1 - lb0 < 1.0, nc))
    if nc == 9:  # the sweep found what the line or the run already gave
        good &= ~(np.isin(q, (4, 5, 6)) & np.repeat((np.abs(la2 - la0) < 1.0)
                                                    | (np.abs(la2 - la1) < 1.0), nc))
        good &= ~(np.isin(q, (6, 7, 8)) & np.repeat((np.abs(lb2 - lb0) < 1.0)
                                                    | (np.abs(lb2 - lb1) < 1.0), nc))
    sel = np.flatnonzero(good)
    if len(sel) == 0:
        return e3
    own, LA, LB = own[sel], LA[sel], LB[sel]
    Po, Ua, Ub = P[own], ua[own], ub[own]
    st = max(int(ev.band), 1)
    steps = _symmetric_steps(int(prm.lcomp_search_px), st)
    m, ns = len(own), len(steps)
    floor = prm.lcomp_side_support

    def best(Lfix, Lvar, U_along, U_off, alive):
        # the synthetic side parallel to U_along at Lvar (+ steps) along U_off, Lfix long
        off = (Lvar[:, None] + steps[None, :])
        sup = np.full((m, ns), -1.0)
        r, j = np.nonzero(np.broadcast_to(alive[:, None], (m, ns)))
        A = Po[r] + off[r, j][:, None] * U_off[r]
        B = A + Lfix[r][:, None] * U_along[r]
        sup[r, j] = np.nan_to_num(ev.support_above(A, B, floor), nan=1.0)
        jb = np.argmax(sup, axis=1)  # first maximum: the smallest move
        return off[np.arange(m), jb], sup[np.arange(m), jb]

    LBb, sa = best(LA, LB, Ua, Ub, np.ones(m, bool))  # side parallel to a, at LB along b
    LAb, sb = best(LB, LA, Ub, Ua, sa > floor)        # side parallel to b, at LA along a
    bel = np.minimum(C.belief[k][own], np.minimum(sa, sb))
    keep = (sa > floor) & (sb > floor)
    keep &= (LAb >= prm.complement_min_side_px) & (LBb >= prm.complement_min_side_px)
    keep &= np.maximum(LAb, LBb) <= prm.lcomp_max_aspect * np.minimum(LAb, LBb)
    # One completion per corner: the most believed, then the largest.
    kk = np.flatnonzero(keep)
    o = np.lexsort((-(LAb[kk] * LBb[kk]), -bel[kk], own[kk]))
    kk = kk[o][np.r_[True, own[kk][o][1:] != own[kk][o][:-1]]] if len(kk) else kk
    keep = np.zeros(m, bool)
    keep[kk] = True
    Xa = Po + LAb[:, None] * Ua
    Xb = Po + LBb[:, None] * Ub
    X4 = Xa + LBb[:, None] * Ub
    V = np.stack([Xa, Po, Xb, X4], axis=1)[keep]
    lines = np.column_stack([a[k][own], b[k][own], np.full(m, -1), np.full(m, -1)])[keep]
    return V, bel[keep].astype(np.float32), lines.astype(np.int64)


@numba.njit(cache=True, nogil=True)
def _absorb_pick_nb(qi, e, q1, q2, lines, p1, p2, u, nrm, mid, base, side_base, ubel,
                    max_ang_deg, min_overlap, max_dist, par_max_deg, bel_min):
    # pragma: no cover - compiled; checked against _absorb_pick_py
    # Per synthetic side (qi ascending, its candidate lines e in order): the candidate of
    # largest overlap, then nearest, then first, among those passing the absorb tests; the
    # same arithmetic as _absorb_pick_py, one pass, no temporaries.
    m = len(qi)
    out_q = np.empty(m, np.int64)
    out_e = np.empty(m, np.int64)
    out_b = np.empty(m)
    cnt = 0
    k = 0
    while k < m:
        q = qi[k]
        best = -1
        bf = 0.0
        bd = 0.0
        bb = 0.0
        qdx = q2[q, 0] - q1[q, 0]
        qdy = q2[q, 1] - q1[q, 1]
        qlen = math.hypot(qdx, qdy)
        wx = qdx / qlen
        wy = qdy / qlen
        b = base[q]
        while k < m and qi[k] == q:
            j = e[k]
            k += 1
            if j == lines[q, 0] or j == lines[q, 1] or j == lines[q, 2]:
                continue
            c = min(max(abs(wx * u[j, 0] + wy * u[j, 1]), 0.0), 1.0)
            if math.degrees(math.acos(c)) > max_ang_deg:
                continue
            ax = p1[j, 0] - q1[q, 0]
            ay = p1[j, 1] - q1[q, 1]
            bx = p2[j, 0] - q1[q, 0]
            by = p2[j, 1] - q1[q, 1]
            t1 = ax * wx + ay * wy
            t2 = bx * wx + by * wy
            h1 = wx * ay - wy * ax
            h2 = wx * by - wy * bx
            lo = min(max(min(t1, t2), 0.0), qlen)
            hi = min(max(max(t1, t2), 0.0), qlen)
            frac = (hi - lo) / qlen
            if not frac >= min_overlap:
                continue
            dt = t2 - t1 if abs(t2 - t1) > 1e-9 else 1.0
            off_lo = h1 + (lo - t1) / dt * (h2 - h1)
            off_hi = h1 + (hi - t1) / dt * (h2 - h1)
            dist = max(abs(off_lo), abs(off_hi))
            if not dist <= max_dist:
                continue
            # Beyond the base like the synthetic side, parallel to it (_parallel_belief; the
            # base lies on the side of j that holds the base by construction).
            sa = np.sign(nrm[b, 0] * (mid[j, 0] - p1[b, 0]) + nrm[b, 1] * (mid[j, 1] - p1[b, 1]))
            ca = min(max(abs(u[b, 0] * u[j, 0] + u[b, 1] * u[j, 1]), 0.0), 1.0)
            ang = math.degrees(math.acos(ca))
            par = 1.0 - ang / par_max_deg if (sa == side_base[q] and ang < par_max_deg) else 0.0
            nb = min(float(ubel[q]), par)
            if not nb > bel_min:
                continue
            if best < 0 or frac > bf or (frac == bf and dist < bd):
                best = j
                bf = frac
                bd = dist
                bb = nb
        if best >= 0:
            out_q[cnt] = q
            out_e[cnt] = best
            out_b[cnt] = bb
            cnt += 1
    return out_q[:cnt], out_e[:cnt], out_b[:cnt]


def _absorb_pick_py(L: _Lines, qi, e, q1, q2, lines, U: _USet, prm: ShapeParams):
    """Reference for :func:`_absorb_pick_nb` (numpy over all candidate pairs)."""
    ok = (e != lines[qi, 0]) & (e != lines[qi, 1]) & (e != lines[qi, 2])
    qi, e = qi[ok], e[ok]
    qd = q2[qi] - q1[qi]
    qlen = np.hypot(qd[:, 0], qd[:, 1])
    w = qd / qlen[:, None]
    ang = np.degrees(np.arccos(np.clip(np.abs(_dot(w, L.u[e])), 0.0, 1.0)))
    t1 = _dot(L.p1[e] - q1[qi], w)
    t2 = _dot(L.p2[e] - q1[qi], w)
    h1 = _cross(w, L.p1[e] - q1[qi])
    h2 = _cross(w, L.p2[e] - q1[qi])
    lo = np.clip(np.minimum(t1, t2), 0.0, qlen)
    hi = np.clip(np.maximum(t1, t2), 0.0, qlen)
    frac = (hi - lo) / qlen
    # Perpendicular offset of the line at both ends of the overlap (linear along the line).
    with np.errstate(divide="ignore", invalid="ignore"):
        dt = np.where(np.abs(t2 - t1) > 1e-9, t2 - t1, 1.0)
        off_lo = h1 + (lo - t1) / dt * (h2 - h1)
        off_hi = h1 + (hi - t1) / dt * (h2 - h1)
    dist = np.maximum(np.abs(off_lo), np.abs(off_hi))
    ok = (ang <= prm.absorb_max_angle_deg) & (frac >= prm.absorb_min_overlap)
    ok &= dist <= prm.absorb_distance_px
    qi, e, frac, dist = qi[ok], e[ok], frac[ok], dist[ok]
    # The absorbing line must lie beyond the base like the synthetic side, and be parallel to it.
    side_e = np.sign(_dot(L.n[e], L.mid[U.base[qi]] - L.p1[e])).astype(np.int8)
    par = _parallel_belief(L, U.base[qi], U.side_base[qi], e, side_e, prm.parallel_max_angle_deg)
    new_bel = np.minimum(U.belief[qi], par)
    ok = new_bel > prm.complement_belief_min
    qi, e, frac, dist, new_bel = qi[ok], e[ok], frac[ok], dist[ok], new_bel[ok]
    # Best per synthetic side: the largest overlap, then the nearest.
    order = np.lexsort((dist, -frac, qi))
    qi, e, new_bel = qi[order], e[order], new_bel[order]
    first = np.r_[True, qi[1:] != qi[:-1]]
    return qi[first], e[first], new_bel[first]


def _lines_near_boxes(L: _Lines, lo: np.ndarray, hi: np.ndarray, margin: float,
                      cell: float = 16.0) -> np.ndarray | None:
    """Ids of the lines whose bounding box meets a cell (of ``cell`` px) that one of the boxes
    [lo, hi] grown by ``margin`` meets: a superset of the lines passing within ``margin`` of
    anything inside the boxes (a summed-area table of the marked cells; None, i.e. all lines,
    when the boxes span too many cells)."""
    if len(lo) == 0:
        return np.zeros(0, np.int64)
    blo = np.floor((lo - margin) / cell).astype(np.int64)
    bhi = np.floor((hi + margin) / cell).astype(np.int64)
    c0 = blo.min(axis=0)
    nx, ny = (bhi.max(axis=0) - c0 + 1).tolist()
    if nx * ny > (1 << 22):
        return None
    # Mark the boxes' cell rectangles by 2-D differences, then count marks by prefix sums.
    d = np.zeros((nx + 1, ny + 1), np.int32)
    a, b = blo - c0, bhi - c0 + 1
    np.add.at(d, (a[:, 0], a[:, 1]), 1)
    np.add.at(d, (b[:, 0], a[:, 1]), -1)
    np.add.at(d, (a[:, 0], b[:, 1]), -1)
    np.add.at(d, (b[:, 0], b[:, 1]), 1)
    marked = (d.cumsum(0).cumsum(1)[:nx, :ny] > 0).astype(np.int64)
    sat = np.zeros((nx + 1, ny + 1), np.int64)
    sat[1:, 1:] = marked.cumsum(0).cumsum(1)
    llo = np.floor(np.minimum(L.p1, L.p2) / cell).astype(np.int64) - c0
    lhi = np.floor(np.maximum(L.p1, L.p2) / cell).astype(np.int64) - c0
    x0 = np.clip(llo[:, 0], 0, nx)
    y0 = np.clip(llo[:, 1], 0, ny)
    x1 = np.clip(lhi[:, 0] + 1, 0, nx)
    y1 = np.clip(lhi[:, 1] + 1, 0, ny)
    cnt = sat[x1, y1] - sat[x0, y1] - sat[x1, y0] + sat[x0, y0]
    return np.flatnonzero((cnt > 0) & (x1 > x0) & (y1 > y0))


def _absorb(L: _Lines, V: np.ndarray, bel: np.ndarray, lines: np.ndarray, U: _USet,
            prm: ShapeParams):
    """Neighbour-absorb rule: replace a synthetic side (V[:,3] -> V[:,0]) by a nearby real line."""
    P = len(bel)
    absorber = np.full(P, -1, np.int64)
    if P == 0:
        return V, bel, absorber
    q1, q2 = V[:, 0], V[:, 3]  # the synthetic side, from arm a's end to arm c's end
    grid = _SegmentGrid(L, max(32.0, 2.0 * prm.absorb_distance_px),
                        _lines_near_boxes(L, np.minimum(q1, q2), np.maximum(q1, q2),
                                          prm.absorb_distance_px + 1.0))
    qi, e = grid.candidates(q1, q2, max_pairs=_MAX_GRID_PAIRS)
    # The tests of every candidate in one compiled pass (the numpy version, _absorb_pick_py,
    # spent ~50 ms on the 160,000 candidates of a dense 4096^2 tile).
    qi, e, new_bel = _absorb_pick_nb(
        qi, e, np.ascontiguousarray(q1), np.ascontiguousarray(q2), np.ascontiguousarray(lines),
        L.p1, L.p2, L.u, L.n, L.mid, U.base.astype(np.int64), U.side_base.astype(np.float64),
        U.belief, float(prm.absorb_max_angle_deg), float(prm.absorb_min_overlap),
        float(prm.absorb_distance_px), float(prm.parallel_max_angle_deg),
        float(prm.complement_belief_min))
    if len(qi) == 0:
        return V, bel, absorber
    V = V.copy()
    bel = bel.copy()
    V[qi, 0] = _intersect_lines(V[qi, 1], L.u[U.arm_a[qi]], L.p1[e], L.u[e])
    V[qi, 3] = _intersect_lines(V[qi, 2], L.u[U.arm_c[qi]], L.p1[e], L.u[e])
    bel[qi] = new_bel
    absorber[qi] = e
    return V, bel, absorber


# --------------------------------------------------------------------------------------------
# Image evidence: oriented edge support along segments (numba kernel + numpy reference)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _segment_hits_nb(gx, gy, A, B, counts, trim, band, tau, cos_min):  # pragma: no cover
    h, w = gx.shape
    total = 0
    for i in range(len(counts)):
        total += counts[i]
    hit = np.zeros(total, np.bool_)
    inside = np.zeros(total, np.bool_)
    k = 0
    c2 = cos_min * cos_min
    for i in range(len(counts)):
        dx = B[i, 0] - A[i, 0]
        dy = B[i, 1] - A[i, 1]
        ln = math.sqrt(dx * dx + dy * dy)
        if ln <= 0.0:
            k += counts[i]
            continue
        ux = dx / ln
        uy = dy / ln
        nx = -uy
        ny = ux
        span = max(ln - 2.0 * trim, 0.0)
        n = counts[i]
        for s in range(n):
            t = trim + (s + 0.5) * span / n
            px = A[i, 0] + t * ux
            py = A[i, 1] + t * uy
            if px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5:
                inside[k] = True
                for oi in range(2 * band + 1):  # 0, +1, -1, ...: nearest first, same result
                    o = (oi + 1) // 2 if oi % 2 == 1 else -((oi + 1) // 2)
                    qx = int(math.floor(px + o * nx + 0.5))
                    qy = int(math.floor(py + o * ny + 0.5))
                    if qx < 0 or qy < 0 or qx >= w or qy >= h:
                        continue
                    g0 = gx[qy, qx]
                    g1 = gy[qy, qx]
                    c = abs(g0 * nx + g1 * ny)
                    if c >= tau and c * c >= c2 * (g0 * g0 + g1 * g1):
                        hit[k] = True
                        break
            k += 1
    return hit, inside


#: The sampling kernels below request the gradients of the sample this many places ahead on
#: the segment (and, while sampling one segment, of the next segment's first samples): a
#: probe reads gx and gy at up to 2 band + 1 pixels across the segment, so a segment
#: touches new cache lines of both 64 MB images every few samples, and the out-of-order
#: window alone keeps few of those misses in flight. A hint only: no effect on results
#: (dense 4096^2 tile, the 21 support calls of organise, CPU: ~74 -> ~57 ms; 8 ahead with the
#: band's two ends and centre was the best of the variants tried -- 4 or 16 ahead, all of
#: the band's pixels -- by a few ms; in the bounded support of the bottom search and in the
#: side sweep it gained nothing measurable and is not used).
_PROBE_AHEAD = 8


@numba.njit(cache=True, nogil=True, inline="always")
def _prefetch_probes(gx, gy, px, py, nx, ny, band):  # pragma: no cover - compiled
    # The pixels of the band's ends and centre at sample (px, py), clamped into the image.
    # Unrolled: an inlined helper with a loop (a branch) around array uses costs numba's
    # atomic reference counting of the arrays at every call.
    h, w = gx.shape
    qx = min(max(int(px + 0.5), 0), w - 1)
    qy = min(max(int(py + 0.5), 0), h - 1)
    _prefetch(gx, qy, qx)
    _prefetch(gy, qy, qx)
    qx = min(max(int(px - band * nx + 0.5), 0), w - 1)
    qy = min(max(int(py - band * ny + 0.5), 0), h - 1)
    _prefetch(gx, qy, qx)
    _prefetch(gy, qy, qx)
    qx = min(max(int(px + band * nx + 0.5), 0), w - 1)
    qy = min(max(int(py + band * ny + 0.5), 0), h - 1)
    _prefetch(gx, qy, qx)
    _prefetch(gy, qy, qx)


@numba.njit(cache=True, nogil=True)
def _prefetch_segment(gx, gy, ax, ay, bx, by, n, trim, band):  # pragma: no cover - compiled
    # The first _PROBE_AHEAD samples of segment a -> b sampled n times (as the kernels do).
    dx = bx - ax
    dy = by - ay
    ln = math.sqrt(dx * dx + dy * dy)
    if ln > 0.0 and n > 0:
        ux = dx / ln
        uy = dy / ln
        span = max(ln - 2.0 * trim, 0.0)
        for s in range(min(_PROBE_AHEAD, n)):
            t = trim + (s + 0.5) * span / n
            _prefetch_probes(gx, gy, ax + t * ux, ay + t * uy, -uy, ux, band)


@numba.njit(cache=True, nogil=True)
def _segment_support_nb(gx, gy, A, B, counts, trim, band, tau, cos_min, floor):
    # pragma: no cover - compiled; checked against _segment_support_py
    # The supported fraction of each segment, as _segment_hits_nb samples it, but a segment
    # stops being sampled as soon as its misses push the fraction to <= floor (the value then
    # returned is that bound, <= floor): callers only need to know it cannot pass floor.
    h, w = gx.shape
    out = np.full(len(counts), np.nan)
    c2 = cos_min * cos_min
    for i in range(len(counts)):
        dx = B[i, 0] - A[i, 0]
        dy = B[i, 1] - A[i, 1]
        ln = math.sqrt(dx * dx + dy * dy)
        if ln <= 0.0:
            continue
        ux = dx / ln
        uy = dy / ln
        nx = -uy
        ny = ux
        span = max(ln - 2.0 * trim, 0.0)
        n = counts[i]
        # samples inside the image (cheap: no pixel reads; all of them when both ends lie a
        # pixel inside, as the samples lie between them)
        if _well_inside(A[i, 0], A[i, 1], B[i, 0], B[i, 1], w, h, trim):
            ni = n
        else:
            ni = 0
            for s in range(n):
                t = trim + (s + 0.5) * span / n
                px = A[i, 0] + t * ux
                py = A[i, 1] + t * uy
                if px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5:
                    ni += 1
        if i + 1 < len(counts):
            _prefetch_segment(gx, gy, A[i + 1, 0], A[i + 1, 1], B[i + 1, 0], B[i + 1, 1],
                              counts[i + 1], trim, band)
        if ni == 0:
            continue
        miss_max = (1.0 - floor) * ni  # more misses than this: fraction <= floor
        nh = 0
        miss = 0
        stopped = False
        for s in range(n):
            if s + _PROBE_AHEAD < n:
                t = trim + (s + _PROBE_AHEAD + 0.5) * span / n
                _prefetch_probes(gx, gy, A[i, 0] + t * ux, A[i, 1] + t * uy, nx, ny, band)
            t = trim + (s + 0.5) * span / n
            px = A[i, 0] + t * ux
            py = A[i, 1] + t * uy
            if not (px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5):
                continue
            hit = False
            for oi in range(2 * band + 1):  # 0, +1, -1, ...: nearest first, same result
                o = (oi + 1) // 2 if oi % 2 == 1 else -((oi + 1) // 2)
                qx = int(math.floor(px + o * nx + 0.5))
                qy = int(math.floor(py + o * ny + 0.5))
                if qx < 0 or qy < 0 or qx >= w or qy >= h:
                    continue
                g0 = gx[qy, qx]
                g1 = gy[qy, qx]
                c = abs(g0 * nx + g1 * ny)
                if c >= tau and c * c >= c2 * (g0 * g0 + g1 * g1):
                    hit = True
                    break
            if hit:
                nh += 1
            else:
                miss += 1
                if miss >= miss_max:
                    stopped = True
                    break
        out[i] = (ni - miss) / ni if stopped else nh / ni
    return out


def _segment_support_py(gx, gy, A, B, counts, trim, band, tau, cos_min, floor):
    """Reference for :func:`_segment_support_nb`: the exact supported fraction (NaN outside the
    image); the kernel agrees where this is > floor and returns a value <= floor elsewhere."""
    counts = np.asarray(counts, np.int64)
    hit, inside = _segment_hits_py(gx, gy, A, B, counts, trim, band, tau, cos_min)
    owner = np.repeat(np.arange(len(counts)), counts)
    nh = np.bincount(owner, weights=hit, minlength=len(counts))
    ni = np.bincount(owner, weights=inside, minlength=len(counts))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ni > 0, nh / ni, np.nan)


@numba.njit(cache=True, nogil=True)
def _well_inside(ax, ay, bx, by, w, h, trim):  # pragma: no cover - compiled
    # Both ends at least trim + 1 px inside the pixel-centre box: every sample (between the
    # ends, or within trim of an end on a segment shorter than 2 trim; off it by rounding
    # only, ~1e-13 px) passes the samplers' in-image test.
    m = max(trim, 0.0) + 1.0
    return (min(ax, bx) >= m - 0.5 and max(ax, bx) <= w - 0.5 - m
            and min(ay, by) >= m - 0.5 and max(ay, by) <= h - 0.5 - m)


@numba.njit(cache=True, nogil=True)
def _hit_at(gx, gy, px, py, nx, ny, band, tau, c2):  # pragma: no cover - compiled
    h, w = gx.shape
    for oi in range(2 * band + 1):  # 0, +1, -1, ...: nearest first, same result
        o = (oi + 1) // 2 if oi % 2 == 1 else -((oi + 1) // 2)
        qx = int(math.floor(px + o * nx + 0.5))
        qy = int(math.floor(py + o * ny + 0.5))
        if qx < 0 or qy < 0 or qx >= w or qy >= h:
            continue
        g0 = gx[qy, qx]
        g1 = gy[qy, qx]
        c = abs(g0 * nx + g1 * ny)
        if c >= tau and c * c >= c2 * (g0 * g0 + g1 * g1):
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _sweep_side_nb(gx, gy, P, Q, dP, dQ, nsteps, trim, band, tau, cos_min, coarse, floor,
                   step):
    # pragma: no cover - compiled; checked against _sweep_side_py
    # For each side P -> Q moved by s * (dP, dQ), s = step, 2 step, ... <= nsteps: the first s
    # where the side is supported (the fraction of its samples, as _segment_hits_nb takes them,
    # with an edge across it) above floor; first screened on `coarse` evenly spread samples
    # (more than the floor's share of them hit). -1 if none. A side that has left the image
    # does not come back (the image is convex): the sweep stops there.
    h, w = gx.shape
    n = len(nsteps)
    out = np.full(n, -1, np.int64)
    c2 = cos_min * cos_min
    for i in range(n):
        was_in = False
        for s in range(step, nsteps[i] + 1, step):
            ax = P[i, 0] + s * dP[i, 0]
            ay = P[i, 1] + s * dP[i, 1]
            bx = Q[i, 0] + s * dQ[i, 0]
            by = Q[i, 1] + s * dQ[i, 1]
            dx = bx - ax
            dy = by - ay
            ln = math.sqrt(dx * dx + dy * dy)
            if ln <= 0.0:
                continue
            ux = dx / ln
            uy = dy / ln
            span = max(ln - 2.0 * trim, 0.0)
            m = max(int(math.ceil(ln - 2.0 * trim)), 1)
            # coarse screen (over its samples inside the image: a side cut by the border
            # is judged on its part inside, as the full support is)
            k = min(coarse, m)
            nh = 0
            kin = 0
            for j in range(k):
                t = trim + (j + 0.5) * span / k
                px = ax + t * ux
                py = ay + t * uy
                if px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5:
                    kin += 1
                    if _hit_at(gx, gy, px, py, -uy, ux, band, tau, c2):
                        nh += 1
            # Is any sample inside the image? (a coarse hit is one; else look, stopping at the
            # first: the count itself is needed only for a full evaluation.)
            anyin = nh > 0
            if not anyin:
                for j in range(m):
                    t = trim + (j + 0.5) * span / m
                    px = ax + t * ux
                    py = ay + t * uy
                    if px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5:
                        anyin = True
                        break
            if not anyin:
                if was_in:
                    break
                continue
            was_in = True
            if kin > 0 and nh <= floor * kin:
                continue
            # full support (inside the image only), early exit once it cannot pass
            ni = 0
            for j in range(m):
                t = trim + (j + 0.5) * span / m
                px = ax + t * ux
                py = ay + t * uy
                if px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5:
                    ni += 1
            miss = 0
            nh = 0
            for j in range(m):
                t = trim + (j + 0.5) * span / m
                px = ax + t * ux
                py = ay + t * uy
                if not (px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5):
                    continue
                if _hit_at(gx, gy, px, py, -uy, ux, band, tau, c2):
                    nh += 1
                else:
                    miss += 1
                    if miss >= (1.0 - floor) * ni:
                        break
            if nh > floor * ni:
                out[i] = s
                break
    return out


def _sweep_side_py(gx, gy, P, Q, dP, dQ, nsteps, trim, band, tau, cos_min, coarse, floor,
                   step):
    """Reference for :func:`_sweep_side_nb` (plain loops over the numpy support reference)."""
    out = np.full(len(nsteps), -1, np.int64)
    for i in range(len(nsteps)):
        was_in = False
        for s in range(step, int(nsteps[i]) + 1, step):
            A = (P[i] + s * dP[i])[None]
            B = (Q[i] + s * dQ[i])[None]
            ln = float(np.hypot(*(B - A)[0]))
            if ln <= 0:
                continue
            m = max(int(math.ceil(ln - 2.0 * trim)), 1)
            k = min(coarse, m)
            sup = _segment_support_py(gx, gy, A, B, np.array([m]), trim, band, tau, cos_min,
                                      floor)[0]
            if not np.isfinite(sup):
                if was_in:
                    break
                continue
            was_in = True
            hit, ins = _segment_hits_py(gx, gy, A, B, np.array([k]), trim, band, tau, cos_min)
            if ins.any() and hit.sum() <= floor * ins.sum():
                continue
            if sup > floor:
                out[i] = s
                break
    return out


@numba.njit(cache=True, nogil=True)
def _support_bounded(gx, gy, ax, ay, bx, by, trim, band, tau, c2, need, strict):
    # pragma: no cover - compiled
    # Supported fraction of segment a -> b sampled as Evidence.support does (0 outside the
    # image); sampling stops once the fraction cannot reach `need` (cannot exceed it when
    # `strict`), returning that upper bound.
    h, w = gx.shape
    dx = bx - ax
    dy = by - ay
    ln = math.sqrt(dx * dx + dy * dy)
    n = max(int(math.ceil(ln - 2.0 * trim)), 1)
    if ln <= 0.0:
        return 0.0
    ux = dx / ln
    uy = dy / ln
    span = max(ln - 2.0 * trim, 0.0)
    if _well_inside(ax, ay, bx, by, w, h, trim):  # all samples inside (they lie between the ends)
        ni = n
    else:
        ni = 0
        for s in range(n):
            t = trim + (s + 0.5) * span / n
            px = ax + t * ux
            py = ay + t * uy
            if px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5:
                ni += 1
    if ni == 0:
        return 0.0
    nh = 0
    miss = 0
    for s in range(n):
        t = trim + (s + 0.5) * span / n
        px = ax + t * ux
        py = ay + t * uy
        if not (px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5):
            continue
        if _hit_at(gx, gy, px, py, -uy, ux, band, tau, c2):
            nh += 1
        else:
            miss += 1
            u = (ni - miss) / ni
            if u < need or (strict and u <= need):
                return u
    return nh / ni


@numba.njit(cache=True, nogil=True)
def _group_max_support_nb(gx, gy, A, B, group, trim, band, tau, cos_min, tie):
    # pragma: no cover - compiled; checked against Evidence.support
    # Supports of segments A -> B in consecutive groups of `group`, each sampled (as
    # Evidence.support, 0 outside the image) only while it can reach the group's best so far
    # minus `tie`: exact for every segment within `tie` of its group's maximum, some value
    # below (maximum - tie) for the others.
    n = len(A)
    c2 = cos_min * cos_min
    out = np.empty(n)
    for g0 in range(0, n, group):
        best = -np.inf
        for c in range(g0, min(g0 + group, n)):
            v = _support_bounded(gx, gy, A[c, 0], A[c, 1], B[c, 0], B[c, 1], trim, band, tau,
                                 c2, best - tie, False)
            out[c] = v
            if v > best:
                best = v
    return out


@numba.njit(cache=True, nogil=True)
def _best_bottoms_nb(gx, gy, A, B, owner, s_v, lean, trim, band, tau, cos_min, floor):
    # pragma: no cover - compiled; checked against _best_bottoms_py
    # Candidates grouped by owner (ascending): per owner the candidate of largest
    # min(support(A -> B), s_v), then longest lean, then first; only beliefs > floor.
    n = len(owner)
    c2 = cos_min * cos_min
    pick = np.empty(n, np.int64)
    bel = np.empty(n)
    m = 0
    i = 0
    while i < n:
        j = i
        while j < n and owner[j] == owner[i]:
            j += 1
        best = -1
        bb = floor
        bl = -np.inf
        for c in range(i, j):
            sv = s_v[c]
            # can c still win? (belief > bb, or equal with a longer lean once one is found)
            tie_ok = best >= 0 and lean[c] > bl
            if sv < bb or (sv == bb and not tie_ok):
                continue
            sb = _support_bounded(gx, gy, A[c, 0], A[c, 1], B[c, 0], B[c, 1], trim, band, tau,
                                  c2, bb, not tie_ok)
            b = min(sb, sv)
            if b > bb or (b == bb and tie_ok):
                best = c
                bb = b
                bl = lean[c]
        if best >= 0:
            pick[m] = best
            bel[m] = bb
            m += 1
        i = j
    return pick[:m], bel[:m]


def _best_bottoms_py(gx, gy, A, B, owner, s_v, lean, trim, band, tau, cos_min, floor):
    """Reference for :func:`_best_bottoms_nb`: exact supports, then the lexicographic choice."""
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    ln = np.hypot(*(B - A).T)
    counts = np.maximum(np.ceil(ln - 2.0 * trim), 1).astype(np.int64)
    sup = np.nan_to_num(_segment_support_py(gx, gy, A, B, counts, trim, band, tau, cos_min,
                                            floor), nan=0.0)
    sup = np.where(ln > 0, sup, 0.0)
    b = np.minimum(sup, s_v)
    o = np.lexsort((np.arange(len(owner)), -lean, -b, owner))
    o = o[np.r_[True, owner[o][1:] != owner[o][:-1]]] if len(o) else o
    o = o[b[o] > floor]
    return o.astype(np.int64), b[o]


def _segment_hits_py(gx, gy, A, B, counts, trim, band, tau, cos_min):
    """Reference for :func:`_segment_hits_nb` (vectorised numpy, same sample positions)."""
    h, w = gx.shape
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    counts = np.asarray(counts, np.int64)
    d = B - A
    ln = np.hypot(d[:, 0], d[:, 1])
    u = d / np.where(ln > 0, ln, 1.0)[:, None]
    nrm = np.column_stack([-u[:, 1], u[:, 0]])
    owner, pos = _expand_ranges(np.zeros(len(counts), np.int64), counts)
    span = np.maximum(ln - 2.0 * trim, 0.0)
    t = trim + (pos + 0.5) * span[owner] / np.maximum(counts[owner], 1)
    p = A[owner] + t[:, None] * u[owner]
    inside = (p[:, 0] >= -0.5) & (p[:, 0] < w - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] < h - 0.5)
    inside &= ln[owner] > 0
    hit = np.zeros(len(p), bool)
    n = nrm[owner]
    for o in range(-band, band + 1):
        q = np.floor(p + o * n + 0.5).astype(np.int64)
        ok = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w) & (q[:, 1] < h)
        qx, qy = np.clip(q[:, 0], 0, w - 1), np.clip(q[:, 1], 0, h - 1)
        g0, g1 = gx[qy, qx].astype(np.float64), gy[qy, qx].astype(np.float64)
        c = np.abs(g0 * n[:, 0] + g1 * n[:, 1])
        hit |= ok & (c >= tau) & (c * c >= cos_min * cos_min * (g0 * g0 + g1 * g1))
    return hit & inside, inside


@dataclass(frozen=True)
class _Evidence:
    """The gradient images and the edge-support test of the evidence stage."""

    gx: np.ndarray
    gy: np.ndarray
    tau: float
    cos_min: float
    band: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.gx.shape

    def hits(self, A, B, counts, trim=0.0):
        A = np.ascontiguousarray(A, np.float64).reshape(-1, 2)
        B = np.ascontiguousarray(B, np.float64).reshape(-1, 2)
        counts = np.ascontiguousarray(counts, np.int64).reshape(-1)
        return _segment_hits_nb(self.gx, self.gy, A, B, counts, float(trim), int(self.band),
                                float(self.tau), float(self.cos_min))

    def support(self, A, B, trim: float = 2.0) -> np.ndarray:
        """Fraction of each segment A -> B (1 sample per px, ``trim`` px left out at both ends,
        where the neighbouring sides' edges would count) with an edge across it; NaN where the
        segment lies outside the image (no evidence either way)."""
        A = np.asarray(A, np.float64).reshape(-1, 2)
        B = np.asarray(B, np.float64).reshape(-1, 2)
        if len(A) == 0:
            return np.zeros(0)
        # The bounded kernel with a floor it never reaches: exact fractions, no per-sample
        # arrays (the same values as counting :meth:`hits`).
        return self.support_above(A, B, -1.0, trim)

    def support_above(self, A, B, floor: float, trim: float = 2.0) -> np.ndarray:
        """:meth:`support`, exact where it exceeds ``floor``; elsewhere some value <= floor
        (sampling stops once the side cannot pass: the evidence stage only thresholds)."""
        A = np.ascontiguousarray(A, np.float64).reshape(-1, 2)
        B = np.ascontiguousarray(B, np.float64).reshape(-1, 2)
        if len(A) == 0:
            return np.zeros(0)
        ln = np.hypot(*(B - A).T)
        counts = np.maximum(np.ceil(ln - 2.0 * trim), 1).astype(np.int64)
        return _segment_support_nb(self.gx, self.gy, A, B, counts, float(trim), int(self.band),
                                   float(self.tau), float(self.cos_min), float(floor))

    def quad_support(self, V: np.ndarray) -> np.ndarray:
        """(P, 4) support of the sides of quads (P, 4, 2); side k runs from vertex k to k+1."""
        V = np.asarray(V, np.float64).reshape(-1, 4, 2)
        return self.support(V, np.roll(V, -1, axis=1)).reshape(-1, 4)


def _make_evidence(edges: Any, prm: "ShapeParams") -> _Evidence:
    try:
        gx = np.ascontiguousarray(edges.gx, dtype=np.float32)
        gy = np.ascontiguousarray(edges.gy, dtype=np.float32)
    except AttributeError as exc:
        raise InputError("edges must have gx and gy gradient images (e.g. an EdgeMap)") from exc
    except (TypeError, ValueError) as exc:
        raise InputError(f"edges.gx / edges.gy must be numeric images: {exc}") from exc
    if gx.ndim != 2 or gx.shape != gy.shape or min(gx.shape) < 1:
        raise InputError(f"edges.gx and edges.gy must be two equal 2-D images, got {gx.shape} "
                         f"and {gy.shape}")
    # Non-finite gradients need no check: every comparison with NaN fails, no support there.
    return _Evidence(gx, gy, prm.evidence_gradient_min,
                     math.cos(math.radians(prm.evidence_max_angle_deg)), prm.evidence_band_px)


# --------------------------------------------------------------------------------------------
# The vanishing point of vertical edges
# --------------------------------------------------------------------------------------------


def _grid_angle(u: np.ndarray, w: np.ndarray, bin_deg: float = 0.5) -> float:
    """Dominant direction (degrees, mod 90) of length-weighted line directions: the street
    grid, along which roofs, footprints and ground markings run (a right angle stays a right
    angle under the camera of CONVENTIONS.md, so both grid axes fall in one mod-90 bin)."""
    a = np.degrees(np.arctan2(u[:, 1], u[:, 0])) % 90.0
    nb = int(round(90.0 / bin_deg))
    hist = np.bincount((a / bin_deg).astype(np.int64) % nb, weights=w, minlength=nb)
    hist = hist + np.roll(hist, 1) + np.roll(hist, -1)
    return (int(np.argmax(hist)) + 0.5) * bin_deg


def _ray_deviation_deg(p: np.ndarray, u: np.ndarray, vp: np.ndarray) -> np.ndarray:
    """Angle (degrees, 0..90) between direction u at point p and the ray from p to vp."""
    r = vp - p
    rn = np.hypot(r[..., 0], r[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.abs(_dot(r, u)) / (rn * np.hypot(u[..., 0], u[..., 1]))
    return np.degrees(np.arccos(np.clip(np.nan_to_num(c, nan=1.0), 0.0, 1.0)))


@numba.njit(cache=True, nogil=True)
def _vp_scores_nb(v, mid, u, ln, cos_tol):  # pragma: no cover - compiled; see _vp_scores_py
    # Length of the lines whose extension passes within the tolerance of each hypothesis.
    out = np.zeros(len(v))
    for i in range(len(v)):
        s = 0.0
        for j in range(len(mid)):
            tx = v[i, 0] - mid[j, 0]
            ty = v[i, 1] - mid[j, 1]
            tn = math.sqrt(tx * tx + ty * ty)
            if tn > 0.0 and abs(tx * u[j, 0] + ty * u[j, 1]) >= cos_tol * tn:
                s += ln[j]
        out[i] = s
    return out


def _vp_scores_py(v, mid, u, ln, cos_tol):
    """Reference for :func:`_vp_scores_nb` (numpy broadcasting)."""
    T = v[:, None, :] - mid[None]
    tn = np.hypot(T[..., 0], T[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.abs(_dot(T, u[None])) / tn
    return ((c >= cos_tol) * ln[None]).sum(axis=1)


def vertical_vanishing_point(
    lines: Any,
    image_shape: tuple[int, int],
    params: "ShapeParams | None" = None,
) -> tuple[np.ndarray | None, float]:
    """Vanishing point of vertical edges (the nadir), estimated from line segments.

    Under the camera of CONVENTIONS.md a horizontal edge keeps its direction (each height is a
    similarity of the ground), so horizontal edges come in the street grid's two parallel
    families, while vertical edges (building corners, window jambs) all point to the nadir
    ``(u0, v0)``. Lines in the grid's directions are set aside; among the rest, intersections of
    random pairs (seeded, deterministic) are scored by the length of lines whose extension
    passes through them within ``vp_tolerance_deg``, and the best one is refined by weighted
    least squares on its inliers.

    Parameters
    ----------
    lines : object with ``p1``, ``p2``
        Line segments (image frame).
    image_shape : (H, W)
    params : ShapeParams, optional

    Returns
    -------
    vp : (2,) float64 or None
        The vanishing point (x, y) in the image frame, or None when the lines do not support one
        (support below ``vp_min_support`` or fewer than ``vp_min_lines`` lines through it,
        e.g. a tile at the nadir where no facade shows).
    support : float
        Length fraction of the non-grid lines passing through ``vp``.
    """
    prm = ShapeParams() if params is None else params
    return _vanishing_point(_prepare(lines), image_shape, prm)


def _vanishing_point(L: _Lines, image_shape, prm: ShapeParams):
    """:func:`vertical_vanishing_point` on prepared lines (organise has them already)."""
    cands = _vp_candidates(L, image_shape, prm, 1)
    if not cands:
        return None, 0.0
    best, support, n_in = cands[0]
    if support < prm.vp_min_support or n_in < prm.vp_min_lines:
        return None, support
    return best, support


def _vp_candidates(L: _Lines, image_shape, prm: ShapeParams, k: int,
                   min_sep_deg: float = 5.0) -> list:
    """The ``k`` best-scored vanishing point hypotheses (refined), at least ``min_sep_deg``
    apart in direction from the tile centre: a list of ``(vp, support, inlier count)``."""
    h, w = (int(v) for v in tuple(image_shape)[:2])
    keep = L.valid & (L.length >= prm.vp_min_line_px)
    if keep.sum() < 8:
        return []
    idx = np.flatnonzero(keep)
    g = _grid_angle(L.u[idx], L.length[idx])
    a = np.degrees(np.arctan2(L.u[idx, 1], L.u[idx, 0])) % 90.0
    dev = np.abs((a - g + 45.0) % 90.0 - 45.0)
    idx = idx[dev > prm.vp_grid_exclusion_deg]
    if len(idx) < 8:
        return []
    # Score against the longest lines only (bounded work on 16-Mpixel tiles).
    idx = idx[np.argsort(-L.length[idx], kind="stable")[:_VP_MAX_LINES]]
    p1, p2, u, ln, mid = L.p1[idx], L.p2[idx], L.u[idx], L.length[idx], L.mid[idx]
    hom = np.cross(np.column_stack([p1, np.ones(len(p1))]), np.column_stack([p2, np.ones(len(p2))]))
    rng = np.random.default_rng(0)
    pw = ln / ln.sum()
    i = rng.choice(len(idx), _VP_HYPOTHESES, p=pw)
    j = rng.choice(len(idx), _VP_HYPOTHESES, p=pw)
    v = np.cross(hom[i], hom[j])
    ok = (i != j) & (np.abs(v[:, 2]) > 1e-12)
    v = v[ok, :2] / v[ok, 2:3]
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    v = v[np.hypot(*(v - centre).T) <= prm.vp_max_distance_px]
    if len(v) == 0:
        return []
    cos_tol = math.cos(math.radians(prm.vp_tolerance_deg))
    score = _vp_scores_nb(np.ascontiguousarray(v), np.ascontiguousarray(mid),
                          np.ascontiguousarray(u), np.ascontiguousarray(ln), cos_tol)
    out: list = []
    dirs: list = []
    for o in np.argsort(-score, kind="stable"):
        d = math.atan2(v[o, 1] - centre[1], v[o, 0] - centre[0])
        if any(abs((math.degrees(d - e) + 180.0) % 360.0 - 180.0) < min_sep_deg for e in dirs):
            continue
        dirs.append(d)
        best = v[o]
        # Least-squares refinement on the inliers: minimise sum w (n . x - c)^2 over the lines.
        for _ in range(2):
            inl = _ray_deviation_deg(mid, u, best) <= prm.vp_tolerance_deg
            if inl.sum() < 2:
                break
            n = np.column_stack([-u[inl, 1], u[inl, 0]])
            c = _dot(n, mid[inl])
            wt = ln[inl]
            M = (n * wt[:, None]).T @ n
            if abs(np.linalg.det(M)) < 1e-9 * max(float(np.trace(M)) ** 2, 1e-300):
                break
            best = np.linalg.solve(M, (n * (wt * c)[:, None]).sum(axis=0))
        inl = _ray_deviation_deg(mid, u, best) <= prm.vp_tolerance_deg
        out.append((np.asarray(best, np.float64), float(ln[inl].sum() / ln.sum()),
                    int(inl.sum())))
        if len(out) == k:
            break
    return out


def _verified_vanishing_point(lines: Any, L: _Lines, image_shape, edges: Any,
                              prm: ShapeParams) -> "Shapes | None":
    """When the lines do not support a vanishing point clearly (beyond the paper).

    With the street grid within a few degrees of the rays to the nadir, a building's vertical
    edges run nearly along one family of roof edges: most of them are fused into those lines
    or left out of the vote as grid lines, and the true point gets too few votes to pass
    ``vp_min_support`` / ``vp_min_lines`` (on the simulated bench 2 of 200 training tiles, 5
    of the 96 held-out ones; with the true nadir given their walls are found as on any other
    tile). Then those of the ``vp_verify_candidates`` best hypotheses (20 degrees apart) with a
    support of at least ``vp_verify_min_support`` that lie within ``vp_verify_grid_deg`` of a
    street-grid direction, or off it with ``vp_verify_min_lines_off_grid`` lines through them,
    are each tried by organising the tile with it: under the true point the facades hanging
    from the roof edges are walls and the learned ranking believes them; under a chance point
    (a tile at the nadir) or the other grid direction few are believed. The hypothesis under which at least
    ``vp_verify_min_facades`` facades are believed above ``vp_verify_belief``,
    ``vp_verify_ratio`` times as many as under any other, is taken and its result returned;
    else None (module docstring, "A verified vanishing point", for the figures)."""
    # Hypotheses in clearly different directions (a near one is partly right: it is no rival);
    # only those along the street grid are tried: that is where the lines fail (elsewhere a
    # hypothesis the vote rejected is a chance point, often the far point where the parallel
    # edges of buildings' shadows seem to meet).
    cands = _vp_candidates(L, image_shape, prm, prm.vp_verify_candidates, min_sep_deg=20.0)
    if len(cands) < 1:
        return None
    h, w = (int(v) for v in tuple(image_shape)[:2])
    keep = L.valid & (L.length >= prm.vp_min_line_px)
    g = _grid_angle(L.u[keep], L.length[keep]) if keep.any() else 0.0
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])

    def along_grid(vp):
        d = math.degrees(math.atan2(vp[1] - centre[1], vp[0] - centre[0])) % 90.0
        return abs((d - g + 45.0) % 90.0 - 45.0) <= prm.vp_verify_grid_deg
    sub = replace(prm, vp_verify_candidates=0)
    runs, counts = [], []
    for vp, support, n_in in cands:
        if n_in < 2:
            continue
        if support < prm.vp_verify_min_support or (
                not along_grid(vp) and n_in < prm.vp_verify_min_lines_off_grid):
            counts.append(0)  # not tried; a rival of no facades
            runs.append(None)
            continue
        res = organise(lines, sub, image_shape, edges=edges, vanishing_point=vp)
        P = res.parallelograms
        counts.append(int(((P.source == SOURCE_FACADE)
                           & (P.belief > prm.vp_verify_belief)).sum()))
        runs.append(res)
    if not counts:
        return None
    o = np.argsort(counts)[::-1]
    best = counts[o[0]]
    second = counts[o[1]] if len(o) > 1 else 0
    if (runs[o[0]] is not None and best >= prm.vp_verify_min_facades
            and best >= prm.vp_verify_ratio * max(second, 1)):
        return runs[o[0]]
    return None


# --------------------------------------------------------------------------------------------
# Facades hanging from horizontal lines (vertical edges on rays to the vanishing point)
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _ray_runs_nb(gx, gy, S, R, lmax, band, tau, cos_min, start, start_min, max_gap):
    # pragma: no cover - compiled; checked against _ray_runs_py
    h, w = gx.shape
    n = len(lmax)
    end = np.full(n, -1, np.int64)
    nhit = np.zeros(n, np.int64)
    c2 = cos_min * cos_min
    for i in range(n):
        rx = R[i, 0]
        ry = R[i, 1]
        nx = -ry
        ny = rx
        k0 = -1
        ok_start = False
        win = 0
        last = -1
        gap = 0
        cnt = 0
        if i + 1 < n:  # the next ray's first samples (most rays end within a few px)
            for k in range(min(_PROBE_AHEAD, lmax[i + 1])):
                _prefetch_probes(gx, gy, S[i + 1, 0] + (k + 0.5) * R[i + 1, 0],
                                 S[i + 1, 1] + (k + 0.5) * R[i + 1, 1], -R[i + 1, 1],
                                 R[i + 1, 0], band)
        for k in range(lmax[i]):
            if k + _PROBE_AHEAD < lmax[i]:
                _prefetch_probes(gx, gy, S[i, 0] + (k + _PROBE_AHEAD + 0.5) * rx,
                                 S[i, 1] + (k + _PROBE_AHEAD + 0.5) * ry, nx, ny, band)
            px = S[i, 0] + (k + 0.5) * rx
            py = S[i, 1] + (k + 0.5) * ry
            hit = False
            if px >= -0.5 and px < w - 0.5 and py >= -0.5 and py < h - 0.5:
                for oi in range(2 * band + 1):  # 0, +1, -1, ...: nearest first, same result
                    o = (oi + 1) // 2 if oi % 2 == 1 else -((oi + 1) // 2)
                    qx = int(math.floor(px + o * nx + 0.5))
                    qy = int(math.floor(py + o * ny + 0.5))
                    if qx < 0 or qy < 0 or qx >= w or qy >= h:
                        continue
                    g0 = gx[qy, qx]
                    g1 = gy[qy, qx]
                    c = abs(g0 * nx + g1 * ny)
                    if c >= tau and c * c >= c2 * (g0 * g0 + g1 * g1):
                        hit = True
                        break
            if k0 < 0:
                if hit:
                    k0 = k
                elif k >= start - 1:
                    break  # no vertical edge starts within the first `start` px
            if k0 >= 0 and not ok_start:
                if hit:
                    win += 1
                need = start_min * min(start, lmax[i] - k0)
                if k == k0 + start - 1 or k == lmax[i] - 1:
                    if win >= need:
                        ok_start = True
                    else:
                        break
                elif win + min(k0 + start - 1, lmax[i] - 1) - k < need:
                    break  # the start window can no longer pass: the same -1, sooner
            if hit:
                last = k
                gap = 0
                cnt += 1
            else:
                gap += 1
                if gap > max_gap:
                    break
        if ok_start:
            end[i] = last + 1
            nhit[i] = cnt
    return end, nhit


def _ray_runs_py(gx, gy, S, R, lmax, band, tau, cos_min, start, start_min, max_gap):
    """Reference for :func:`_ray_runs_nb`: along each ray S + t R (1 sample per px, up to
    lmax), where the supported run ends: it must begin within the first ``start`` samples and
    be supported over ``start_min`` of the ``start`` samples from its beginning, and a gap longer
    than ``max_gap`` ends it (-1: no run); and the number of supported samples in it."""
    S = np.asarray(S, np.float64)
    R = np.asarray(R, np.float64)
    lmax = np.asarray(lmax, np.int64)
    hit, _ = _segment_hits_py(gx, gy, S, S + lmax[:, None] * R, lmax, 0.0, band, tau, cos_min)
    end = np.full(len(lmax), -1, np.int64)
    nhit = np.zeros(len(lmax), np.int64)
    k0 = 0
    for i, n in enumerate(lmax):
        hh = [bool(x) for x in hit[k0:k0 + n]]
        k0 += n
        first = next((k for k, x in enumerate(hh) if x), None)
        if first is None or first >= start:
            continue
        m = min(start, n - first)
        if sum(hh[first:first + m]) < start_min * m:
            continue
        last, gap, cnt = -1, 0, 0
        for k, x in enumerate(hh):
            if x:
                last, gap, cnt = k, 0, cnt + 1
            else:
                gap += 1
                if gap > max_gap:
                    break
        end[i], nhit[i] = last + 1, cnt
    return end, nhit


def _symmetric_steps(reach: int, step: int) -> np.ndarray:
    """0, +-step, +-2 step ... within +-reach (px), smallest first. Steps of the evidence band's
    half-width: a side shifted by less is still seen by the same edge pixels."""
    k = np.arange(0, int(reach) // step + 1) * step
    return np.r_[0.0, np.column_stack([k[1:], -k[1:]]).ravel()].astype(np.float64)


def _collinear_chains(L: _Lines, ids: np.ndarray, prm: "ShapeParams", flag: np.ndarray):
    """Tops made of collinear fragments: lines among ``ids`` whose ends are within
    facade_top_gap_px, at most 2 degrees and 2 px apart, are chained (connected components);
    each chain of two or more gives one segment spanning it, on the line of its longest piece.
    A roof edge is often cut by shadows, trees or parapets into pieces that the line fusion of
    paper II.B leaves apart. Also returns, per chain, whether ``flag`` holds for a member."""
    e2 = np.zeros((0, 2))
    none = e2, e2, np.zeros(0, np.int64), np.zeros(0, bool)
    if len(ids) < 2 or prm.facade_top_gap_px <= 0:
        return none
    sub = _Lines(*(getattr(L, f)[ids] for f in L.__dataclass_fields__))
    a, b = _endpoint_line_pairs(sub, prm.facade_top_gap_px, 8,
                                cos_min=math.cos(math.radians(2.0)))
    if len(a) == 0:
        return none
    cos_ok = np.abs(_dot(sub.u[a], sub.u[b])) >= math.cos(math.radians(2.0))
    off = np.maximum(np.maximum(np.abs(_dot(sub.p1[b] - sub.p1[a], sub.n[a])),
                                np.abs(_dot(sub.p2[b] - sub.p1[a], sub.n[a]))),
                     np.maximum(np.abs(_dot(sub.p1[a] - sub.p1[b], sub.n[b])),
                                np.abs(_dot(sub.p2[a] - sub.p1[b], sub.n[b]))))
    ok = cos_ok & (off <= 2.0)
    a, b = a[ok], b[ok]
    if len(a) == 0:
        return none
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(ids)
    _, comp = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)),
                                   directed=False)
    size = np.bincount(comp, minlength=comp.max() + 1)
    m = np.flatnonzero(size[comp] >= 2)
    comp_m = comp[m]
    # The longest piece of each chain carries it; the others' ends project onto its line.
    o = np.lexsort((-sub.length[m], comp_m))
    first = np.r_[True, comp_m[o][1:] != comp_m[o][:-1]]
    lead = np.full(comp.max() + 1, -1, np.int64)
    lead[comp_m[o][first]] = m[o][first]
    ld = lead[comp_m]
    t1 = _dot(sub.p1[m] - sub.p1[ld], sub.u[ld])
    t2 = _dot(sub.p2[m] - sub.p1[ld], sub.u[ld])
    c = np.flatnonzero(lead >= 0)
    tmin = np.full(comp.max() + 1, np.inf)
    tmax = np.full(comp.max() + 1, -np.inf)
    np.minimum.at(tmin, comp_m, np.minimum(t1, t2))
    np.maximum.at(tmax, comp_m, np.maximum(t1, t2))
    l0 = lead[c]
    A = sub.p1[l0] + tmin[c][:, None] * sub.u[l0]
    B = sub.p1[l0] + tmax[c][:, None] * sub.u[l0]
    has = np.zeros(comp.max() + 1, bool)
    np.logical_or.at(has, comp, np.asarray(flag, bool)[ids])
    return A, B, ids[l0], has[c]


def _facades(L: _Lines, vp: np.ndarray, ev: _Evidence, prm: "ShapeParams",
             top_ok: np.ndarray | None = None, dev: np.ndarray | None = None,
             runs: dict | None = None):
    """Facade quads hanging from horizontal lines (departure from the paper, see the module
    docstring): top side a line, vertical sides on the rays from its ends to the vanishing
    point, bottom side parallel to the top where the vertical edges end.

    ``top_ok`` (per line) restricts the tops to lines that can be a roof's edge (a chain of
    fragments qualifies if one of them does): a facade under any other line would be capped by
    ``unattached_facade_belief`` anyway, and on a 16-Mpixel tile most horizontal lines are
    road markings and kerbs.

    Returns ``(V, belief, line_id, tops)``: V (F, 4, 2) ordered top (vertex 0 -> 1, the line),
    right vertical, bottom, left vertical; the belief is the evidence of the synthetic sides;
    ``tops`` = (line id, end 1, end 2) of every top tried (for :func:`_shared_lean_facades`).
    """
    e = np.zeros(0, np.int64)
    empty = np.zeros((0, 4, 2)), np.zeros(0), e, (e, np.zeros((0, 2)), np.zeros((0, 2)))
    if dev is None:  # (organise passes the lines' deviations, computed once)
        dev = _ray_deviation_deg(L.mid, L.u, vp)
    hor = L.valid & (dev >= prm.facade_horizontal_min_deg)
    ids = np.flatnonzero(hor & (L.length >= prm.facade_min_top_px))
    # Chains may be made of shorter fragments (facade_chain_min_px) when they span the
    # shortest top: a roof edge cut into pieces by shadows or trees.
    cids = (np.flatnonzero(hor & (L.length >= prm.facade_chain_min_px))
            if prm.facade_chain_min_px < prm.facade_min_top_px else ids)
    if len(cids) == 0:
        return empty
    # Tops: every line, and every chain of collinear fragments (reported by its longest line).
    ok = np.ones(len(L), bool) if top_ok is None else np.asarray(top_ok, bool)
    cA, cB, cid, cok = _collinear_chains(L, cids, prm, ok)
    cok = cok & (np.hypot(*(cB - cA).T) >= prm.facade_min_top_px)
    keep = ok[ids]
    e1 = np.concatenate([L.p1[ids[keep]], cA[cok]])
    e2 = np.concatenate([L.p2[ids[keep]], cB[cok]])
    ids = np.concatenate([ids[keep], cid[cok]])
    if len(ids) == 0:
        return empty
    d1, d2 = np.hypot(*(vp - e1).T), np.hypot(*(vp - e2).T)
    # A facade's lean never reaches the nadir; near it facades do not show.
    lmax = np.floor(np.minimum(prm.facade_max_lean_px, 0.5 * np.minimum(d1, d2))).astype(np.int64)
    ok = lmax >= prm.facade_min_lean_px
    ids, e1, e2, d1, d2, lmax = ids[ok], e1[ok], e2[ok], d1[ok], d2[ok], lmax[ok]
    if len(ids) == 0:
        return empty
    tops = (ids, e1, e2)
    V, bel, lid = _hang_facades(ids, e1, e2, lmax, vp, ev, prm, runs)
    return V, bel, lid, tops


def _facade_size_ok(A, B, bB, bA, prm: "ShapeParams") -> np.ndarray:
    """Whether the facade quads ``(A, B, bB, bA)`` pass the size rules of :func:`organise`
    (``facade_min_area_px``, ``facade_min_thickness_px``: area over longest side).

    Applied to the lean hypotheses before the best one per top is chosen
    (``facade_size_first``): a top nearly along the rays to the vanishing point (a wall seen
    at a grazing angle) leans along its own edge, so a small lean puts the "bottom" a few px
    from the top, within reach of the top's own edge (or a parapet's shadow); such a sliver
    could win the top's best-lean choice and then be dropped by the size rules, leaving the
    top with no facade. Train tiles: same recall, 3 fewer false facades; held-out: 4 more
    true walls (walls < 10 px 0.18 -> 0.22; the thin facade contour rule alone leaves 0.18).
    """
    V = np.stack([A, B, bB, bA], axis=1)
    area = np.abs(_shoelace(V))
    side = np.hypot(*(np.roll(V, -1, axis=1) - V).transpose(2, 0, 1)).max(axis=1)
    return ~_facade_too_small(area, side, prm)


def _facade_too_small(area: np.ndarray, longest: np.ndarray, prm: "ShapeParams") -> np.ndarray:
    """The facade size rules on areas and longest sides: smaller than ``facade_min_area_px``
    (unless the longest side reaches ``facade_area_long_px``: a long thin wall is no car or
    parking stall) or thinner than ``facade_min_thickness_px`` (area / longest side)."""
    small = area < prm.facade_min_area_px
    if prm.facade_area_long_px > 0:
        small &= longest < prm.facade_area_long_px
    return small | (area < prm.facade_min_thickness_px * longest)


def _hang_facades(ids, e1, e2, lmax, vp, ev: _Evidence, prm: "ShapeParams",
                  runs: dict | None = None):
    """Facades hanging from given tops e1 -> e2 (line ids ``ids``): the vertical edges from
    the ray runs at both ends, the bottom from their ends refined on its support (see
    :func:`_facades`). Returns ``(V, belief, line_id)``; a dict ``runs`` receives, per top,
    the chosen (shifted) ends ``e1``, ``e2``, the runs' ends ``end1``, ``end2`` and hits
    ``nh1``, ``nh2`` (for :func:`_searched_facades`)."""
    e = np.zeros(0, np.int64)
    empty = np.zeros((0, 4, 2)), np.zeros(0), e
    if len(ids) == 0:
        return empty
    d1, d2 = np.hypot(*(vp - e1).T), np.hypot(*(vp - e2).T)
    # Edge evidence along rays towards the vanishing point, 1 sample per px, until the vertical
    # edge ends (the kernel stops there: most rays end within a few px). A line often stops a
    # few px short of the corner (or overshoots it), so each end is also tried shifted by up to
    # +-facade_end_search_px along the line; the longest run wins (on ties the smaller shift).
    u = (e2 - e1) / np.maximum(np.hypot(*(e2 - e1).T), 1e-12)[:, None]
    shifts = _symmetric_steps(prm.facade_end_search_px, max(int(ev.band), 1))
    ns = len(shifts)
    E = np.concatenate([e1[:, None, :] - shifts[None, :, None] * u[:, None, :],
                        e2[:, None, :] + shifts[None, :, None] * u[:, None, :]]).reshape(-1, 2)
    R = vp - E
    dR = np.hypot(R[:, 0], R[:, 1])
    R = R / np.maximum(dR, 1e-12)[:, None]
    # Rays in the order of their start's 64 px cell (row-major): neighbouring rays share cached
    # rows of the gradient images (~10 % less time; each ray's result is its own).
    c = np.floor(E / 64.0).astype(np.int64)
    o = np.argsort(c[:, 1] * (1 << 20) + c[:, 0], kind="stable")
    lm = np.repeat(np.concatenate([lmax, lmax]), ns)
    end_o, nhit_o = _ray_runs_nb(ev.gx, ev.gy, np.ascontiguousarray(E[o]),
                                 np.ascontiguousarray(R[o]), lm[o], int(ev.band),
                                 float(ev.tau), float(ev.cos_min), int(prm.facade_start_px),
                                 0.6, int(prm.facade_gap_px))
    end = np.empty_like(end_o)
    nhit = np.empty_like(nhit_o)
    end[o], nhit[o] = end_o, nhit_o
    best = np.argmax(end.reshape(-1, ns), axis=1)  # first maximum: the smallest shift
    pick = np.arange(len(best)) * ns + best
    end, nhit, E = end[pick], nhit[pick], E[pick]
    n_top = len(ids)
    e1, e2 = E[:n_top], E[n_top:]
    d1, d2 = np.hypot(*(vp - e1).T), np.hypot(*(vp - e2).T)
    end1, end2 = end[:n_top], end[n_top:]
    nh1, nh2 = nhit[:n_top], nhit[n_top:]
    if runs is not None:
        runs.update(e1=e1, e2=e2, end1=end1, end2=end2, nh1=nh1, nh2=nh2)
    # The bottom is the homothety of the top about the vanishing point (both vertical edges
    # end at the same height): a lean l at e1 is l * d2 / d1 at e2. Candidate leans at e1 from
    # either ray's end, each refined by +-facade_search_px (1 px steps) on the bottom's support.
    est = np.stack([end1.astype(np.float64), end2 * d1 / d2], axis=1)
    est = np.where(est >= prm.facade_min_lean_px, est, np.nan)
    steps = _symmetric_steps(prm.facade_search_px, 1)
    lean = (est[:, :, None] + steps[None, None, :]).reshape(len(ids), -1)
    owner = np.repeat(np.arange(len(ids)), lean.shape[1])
    lean = lean.ravel()
    ok = np.isfinite(lean) & (lean >= prm.facade_min_lean_px) & (lean <= lmax[owner])
    owner, lean = owner[ok], lean[ok]
    if len(owner) == 0:
        return empty
    k = 1.0 - lean / d1[owner]
    b1 = vp + k[:, None] * (e1[owner] - vp)
    b2 = vp + k[:, None] * (e2[owner] - vp)
    if prm.facade_size_first:
        ok = _facade_size_ok(e1[owner], e2[owner], b2, b1, prm)
        owner, lean, b1, b2 = owner[ok], lean[ok], b1[ok], b2[ok]
        if len(owner) == 0:
            return empty
    # Vertical support up to the bottom: the run's hit fraction, diluted beyond its end.
    l1 = np.maximum(lean, 1.0)
    l2 = np.maximum(lean * d2[owner] / d1[owner], 1.0)
    s_v1 = np.where(end1[owner] > 0, nh1[owner] / np.maximum(l1, end1[owner]), 0.0)
    s_v2 = np.where(end2[owner] > 0, nh2[owner] / np.maximum(l2, end2[owner]), 0.0)
    s_v = (prm.facade_vertical_weight * np.maximum(s_v1, s_v2)
           + (1 - prm.facade_vertical_weight) * np.minimum(s_v1, s_v2))
    # The belief is min(bottom, verticals) and only a belief above evidence_belief_min can be
    # accepted: the bottom is sampled only where the verticals pass, and only until it cannot
    # pass either (the chosen facade is the same; a rejected one keeps some belief <= floor).
    # Best lean per line (on ties the longer one: a facade ends at the ground, not at a
    # window row); lines whose best belief does not pass evidence_belief_min get none. The
    # kernel samples a bottom only while it can still beat the line's best so far.
    floor = prm.evidence_belief_min
    o, bel = _best_bottoms_nb(ev.gx, ev.gy, np.ascontiguousarray(b2), np.ascontiguousarray(b1),
                              owner.astype(np.int64), np.ascontiguousarray(s_v, np.float64),
                              np.ascontiguousarray(lean, np.float64), 2.0, int(ev.band),
                              float(ev.tau), float(ev.cos_min), float(floor))
    V = np.stack([e1[owner[o]], e2[owner[o]], b2[o], b1[o]], axis=1)
    return V, bel, ids[owner[o]]


def _donor_leans(V: np.ndarray, lines4: np.ndarray, source: np.ndarray, vp: np.ndarray,
                 prm: "ShapeParams"):
    """Top sides (A -> B), their line ids and the homothety ratio about the vanishing point
    (bottom distance / top distance, mean of the two verticals) of facade quads."""
    _, _, first = _quad_classes(V, vp, prm.facade_ray_tolerance_deg)
    top = _facade_top_side(V, vp, first)
    top = np.where(source == SOURCE_FACADE, np.argmax(lines4 >= 0, axis=1), top)
    r = np.arange(len(V))
    A, B = V[r, top], V[r, (top + 1) % 4]
    bA, bB = V[r, (top + 3) % 4], V[r, (top + 2) % 4]  # bottom ends under A and B
    with np.errstate(invalid="ignore", divide="ignore"):
        k = 0.5 * (np.hypot(*(bA - vp).T) / np.hypot(*(A - vp).T)
                   + np.hypot(*(bB - vp).T) / np.hypot(*(B - vp).T))
    return A, B, lines4[r, top], k


def _shared_lean_facades(L: _Lines, tops, V: np.ndarray, lines4: np.ndarray,
                         source: np.ndarray, donor: np.ndarray, vp: np.ndarray,
                         ev: _Evidence, prm: "ShapeParams"):
    """Facades hung with the lean of an accepted neighbouring facade (beyond the paper).

    The walls of a flat-roofed building all end at the ground: under the camera of
    CONVENTIONS.md their bottoms are the roof outline's homothety about the nadir with one
    ratio. Where the lean of a wall cannot be measured by itself (its far vertical edge is
    against a same-coloured neighbour, its bottom has no line, a car hides the corner), it is
    taken from an accepted facade whose top meets this top at a roof corner (their top ends
    within ``shared_corner_px`` of the two top lines' intersection, at least
    ``corner_min_angle_deg`` apart, both tops facing the vanishing point across the roof):
    that is the shared vertical edge of the two walls. The ratio is refined within
    +-``shared_search_px`` (lean at the corner, 1 px steps) on the bottom's edge support; the
    hypothesis is then verified by the evidence of the sides it adds: its belief is
    ``min(corner vertical, max(bottom, far vertical))`` (edge support), no line is required
    there. On tuning (seeds 1-8) ``min(corner, bottom)``, ``w bottom + (1 - w) far`` and their
    min with the corner did 0.01-0.015 worse in recall at the same precision.

    Returns ``(V, belief, line_id)`` as :func:`_facades`.
    """
    e = np.zeros(0, np.int64)
    empty = np.zeros((0, 4, 2)), np.zeros(0), e
    tid, T1, T2 = tops
    d = np.flatnonzero(donor)
    if len(d) == 0 or len(tid) == 0:
        return empty
    DA, DB, dline, dk = _donor_leans(V[d], lines4[d], source[d], vp, prm)
    ok = np.isfinite(dk) & (dk > 0) & (dk < 1)
    DA, DB, dline, dk = DA[ok], DB[ok], dline[ok], dk[ok]
    # Tops whose line already carries an accepted facade need none.
    has = np.zeros(len(L), bool)
    has[dline[dline >= 0]] = True
    keep = ~has[tid]
    tid, T1, T2 = tid[keep], T1[keep], T2[keep]
    if len(tid) == 0 or len(dk) == 0:
        return empty
    R = prm.shared_corner_px
    tree = cKDTree(np.concatenate([DA, DB]))
    nd = len(dk)
    ends = np.concatenate([T1, T2])
    # (top end, donor end) pairs within R, by top end then donor end (what a ball query per
    # top end lists), from one tree-tree query: no Python lists per point.
    sd = tree.sparse_distance_matrix(cKDTree(ends), R, output_type="ndarray")
    if len(sd) == 0:
        return empty
    o = np.lexsort((sd["i"], sd["j"]))
    q = sd["j"][o].astype(np.int64)
    m = sd["i"][o].astype(np.int64)
    t = q % len(tid)
    j = q // len(tid)           # which end of the top is at the corner (0: T1)
    f = m % nd
    fe = m // nd                # which end of the donor's top (0: A)
    # The corner: intersection of the two top lines, at a real angle.
    tu = T2[t] - T1[t]
    tl = np.hypot(tu[:, 0], tu[:, 1])
    tu = tu / np.maximum(tl, 1e-12)[:, None]
    du = DB[f] - DA[f]
    du = du / np.maximum(np.hypot(du[:, 0], du[:, 1]), 1e-12)[:, None]
    sin = np.abs(_cross(tu, du))
    ok = sin >= math.sin(math.radians(prm.corner_min_angle_deg))
    t, j, f, fe, tu, du = t[ok], j[ok], f[ok], fe[ok], tu[ok], du[ok]
    if len(t) == 0:
        return empty
    C = _intersect_lines(T1[t], tu, DA[f], du)
    Ej = np.where((j == 0)[:, None], T1[t], T2[t])
    Ef = np.where((j == 0)[:, None], T2[t], T1[t])  # the top's far end
    Dm = np.where((fe == 0)[:, None], DA[f], DB[f])
    Dfar = np.where((fe == 0)[:, None], DB[f], DA[f])
    ok = (np.hypot(*(C - Ej).T) <= R) & (np.hypot(*(C - Dm).T) <= R)
    # Both tops face the vanishing point across the roof: the roof (the wedge between the two
    # tops at the corner) lies on the far side of each top from the vanishing point.
    w_t = Ef - C
    w_d = Dfar - C
    nt = np.column_stack([-w_t[:, 1], w_t[:, 0]])
    nd_ = np.column_stack([-w_d[:, 1], w_d[:, 0]])
    ok &= np.sign(_dot(nt, vp - C)) == -np.sign(_dot(nt, w_d))
    ok &= np.sign(_dot(nd_, vp - C)) == -np.sign(_dot(nd_, w_t))
    ok &= np.hypot(w_t[:, 0], w_t[:, 1]) >= prm.facade_min_top_px
    t, f, C, Ef = t[ok], f[ok], C[ok], Ef[ok]
    if len(t) == 0:
        return empty
    # Leans at the corner around the donor's, refined on the bottom's support.
    dC = np.hypot(*(vp - C).T)
    dF = np.hypot(*(vp - Ef).T)
    hyp = _lean_walls(C, Ef, dC, dF, (1.0 - dk[f]) * dC, prm.shared_search_px, vp, ev, prm)
    if hyp is None:
        return empty
    own, Vn, s_bot, s_cor, s_far = hyp
    # The shared vertical edge must be there (it is the neighbour's, seen from this side too);
    # of the two sides only this wall has, one suffices (the far vertical edge is often
    # against a same-coloured neighbour, the bottom behind a car or a hedge).
    bel = np.minimum(s_cor, np.maximum(s_bot, s_far))
    return Vn, bel, tid[t[own]]


def _lean_walls(C, Ef, dC, dF, lean0, search_px, vp, ev: _Evidence, prm: "ShapeParams"):
    """Walls under tops ``C -> Ef`` with leans ``lean0 +- search_px`` at C (1 px steps).

    Each lean in ``[facade_min_lean_px, min(facade_max_lean_px, half the distance to the
    vanishing point)]`` gives a bottom (the top's homothety about the vanishing point); per top
    the best-supported bottom is kept (on ties the first). Returns ``(own, V, s_bot, s_cor,
    s_far)`` -- the top each hypothesis hangs from, its quad ``(C, Ef, bottom at Ef, bottom at
    C)`` and the edge support of its bottom, its vertical at C and its far vertical -- or None
    when no lean is in range. Shared by the shared-lean and the one-vertical-line facades.
    """
    steps = _symmetric_steps(search_px, 1)
    lean = (lean0[:, None] + steps[None, :]).ravel()
    own = np.repeat(np.arange(len(C)), len(steps))
    lmax = np.minimum(prm.facade_max_lean_px, 0.5 * np.minimum(dC, dF))[own]
    ok = (lean >= prm.facade_min_lean_px) & (lean <= lmax)
    own, lean = own[ok], lean[ok]
    if len(own) == 0:
        return None
    k = 1.0 - lean / dC[own]
    bC = vp + k[:, None] * (C[own] - vp)
    bF = vp + k[:, None] * (Ef[own] - vp)
    if prm.facade_size_first:
        ok = _facade_size_ok(C[own], Ef[own], bF, bC, prm)
        own, bC, bF = own[ok], bC[ok], bF[ok]
        if len(own) == 0:
            return None
    # Best bottom per hypothesis: the bottoms' kernel with no vertical cap and no floor samples
    # a bottom only while it can beat the hypothesis' best so far.
    o, s_bot = _best_bottoms_nb(ev.gx, ev.gy, np.ascontiguousarray(bF), np.ascontiguousarray(bC),
                                own.astype(np.int64), np.full(len(own), np.inf),
                                np.zeros(len(own)), 2.0, int(ev.band), float(ev.tau),
                                float(ev.cos_min), -1.0)
    own, bC, bF = own[o], bC[o], bF[o]
    # Only beliefs above evidence_belief_min are kept (the others are never accepted): both
    # supports are exact above it and some value <= it otherwise, which leaves every belief
    # above it exact and every other one at most it.
    floor = prm.evidence_belief_min
    s_far = np.nan_to_num(ev.support_above(Ef[own], bF, floor), nan=0.0)
    s_cor = np.nan_to_num(ev.support_above(C[own], bC, floor), nan=0.0)
    return own, np.stack([C[own], Ef[own], bF, bC], axis=1), s_bot, s_cor, s_far


def _vertical_line_facades(L: _Lines, tops, donor_lines: np.ndarray, vp: np.ndarray,
                           dev: np.ndarray, ev: _Evidence, prm: "ShapeParams"):
    """Facades hung from a top and ONE vertical line (beyond the paper).

    On the bench (``--why``, seeds 1-8) most missed walls have a line on their top (the roof
    edge) but on at most one vertical edge and none on the bottom; the ray runs of
    :func:`_hang_facades` start at the top's ends and miss a vertical edge whose upper px are
    hidden or fused with the roof edge's contrast. Here a line pointing to the vanishing point
    (within ``facade_ray_tolerance_deg``, at least ``vline_min_px`` long) is the wall's vertical
    edge when the top's end lies within ``vline_corner_px`` of the intersection C of the two
    lines and the vertical line's upper end (the one farther from the vanishing point) within
    ``vline_gap_px`` of C. Its lower end projected on the ray C -> vanishing point gives the
    lean (relief displacement) at C; the far vertical is the top's other end swept towards the
    vanishing point by the homothetic lean, the bottom the top's homothety about the vanishing
    point (one ratio: both vertical edges end at the ground). The lean is refined within
    +-``vline_search_px`` (1 px steps) on the bottom's support (lines stop a few px short).
    The belief is ``min(vertical at C, combine(bottom, far vertical))`` of edge support
    (``vline_sides``); the semantic caps and the conflict rules then treat it like any facade.
    Tops whose line is flagged in ``donor_lines`` are skipped.

    Returns ``(V, belief, line_id)`` as :func:`_facades`: V ordered C, far top end, far
    bottom, bottom under C; the line id is the top's.
    """
    e = np.zeros(0, np.int64)
    empty = np.zeros((0, 4, 2)), np.zeros(0), e
    tid, T1, T2 = tops
    keep = ~donor_lines[tid]
    tid, T1, T2 = tid[keep], T1[keep], T2[keep]
    vid = np.flatnonzero(L.valid & (L.length >= prm.vline_min_px)
                         & (dev <= prm.facade_ray_tolerance_deg))
    if len(tid) == 0 or len(vid) == 0:
        return empty
    # The vertical line's upper end is the one farther from the vanishing point.
    a, b = L.p1[vid], L.p2[vid]
    far_a = np.hypot(*(a - vp).T) >= np.hypot(*(b - vp).T)
    VU = np.where(far_a[:, None], a, b)
    VL = np.where(far_a[:, None], b, a)
    R = prm.vline_corner_px
    ends = np.concatenate([T1, T2])
    G = prm.vline_gap_px
    sd = cKDTree(VU).sparse_distance_matrix(cKDTree(ends), R + G, output_type="ndarray")
    if len(sd) == 0:
        return empty
    o = np.lexsort((sd["i"], sd["j"]))  # by top end, then vertical line: deterministic
    q = sd["j"][o].astype(np.int64)
    m = sd["i"][o].astype(np.int64)
    t, j = q % len(tid), q // len(tid)  # j: which end of the top is at the corner (0: T1)
    tu = T2[t] - T1[t]
    tu = tu / np.maximum(np.hypot(tu[:, 0], tu[:, 1]), 1e-12)[:, None]
    vu = VL[m] - VU[m]
    vu = vu / np.maximum(np.hypot(vu[:, 0], vu[:, 1]), 1e-12)[:, None]
    ok = np.abs(_cross(tu, vu)) >= math.sin(math.radians(prm.corner_min_angle_deg))
    t, j, m, tu, vu = t[ok], j[ok], m[ok], tu[ok], vu[ok]
    if len(t) == 0:
        return empty
    C = _intersect_lines(T1[t], tu, VU[m], vu)
    Ej = np.where((j == 0)[:, None], T1[t], T2[t])
    Ef = np.where((j == 0)[:, None], T2[t], T1[t])  # the top's far end
    ok = (np.hypot(*(C - Ej).T) <= R) & (np.hypot(*(C - VU[m]).T) <= G)
    ok &= np.hypot(*(Ef - C).T) >= prm.facade_min_top_px
    # The lean at C: the vertical line's lower end projected on the ray C -> vanishing point.
    dC = np.hypot(*(vp - C).T)
    dF = np.hypot(*(vp - Ef).T)
    rC = (vp - C) / np.maximum(dC, 1e-12)[:, None]
    lean0 = _dot(VL[m] - C, rC)
    ok &= np.isfinite(lean0)
    t, m, C, Ef, dC, dF, lean0 = t[ok], m[ok], C[ok], Ef[ok], dC[ok], dF[ok], lean0[ok]
    if len(t) == 0:
        return empty
    hyp = _lean_walls(C, Ef, dC, dF, lean0, prm.vline_search_px, vp, ev, prm)
    if hyp is None:
        return empty
    own, Vn, s_bot, s_cor, s_far = hyp
    if prm.vline_sides == "min":
        s_syn = np.minimum(s_bot, s_far)
    elif prm.vline_sides == "max":
        s_syn = np.maximum(s_bot, s_far)
    else:
        s_syn = 0.5 * (s_bot + s_far)
    bel = np.minimum(s_cor, s_syn)
    return Vn, bel, tid[t[own]]


@numba.njit(cache=True, nogil=True)
def _farthest_bottoms_nb(gx, gy, A, B, owner, trim, band, tau, cos_min, need):
    # pragma: no cover - compiled; checked against _farthest_bottoms_py
    # Candidates grouped by owner (ascending), each group in the caller's order (longest lean
    # first): per owner the first candidate whose support(A -> B) reaches `need`.
    n = len(owner)
    c2 = cos_min * cos_min
    pick = np.empty(n, np.int64)
    sup = np.empty(n)
    m = 0
    i = 0
    while i < n:
        j = i
        while j < n and owner[j] == owner[i]:
            j += 1
        for c in range(i, j):
            s = _support_bounded(gx, gy, A[c, 0], A[c, 1], B[c, 0], B[c, 1], trim, band, tau,
                                 c2, need, False)
            if s >= need:
                pick[m] = c
                sup[m] = s
                m += 1
                break
        i = j
    return pick[:m], sup[:m]


def _farthest_bottoms_py(gx, gy, A, B, owner, trim, band, tau, cos_min, need):
    """Reference for :func:`_farthest_bottoms_nb`: exact supports, then per owner the first
    candidate (in the given order) reaching ``need``."""
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    ln = np.hypot(*(B - A).T)
    counts = np.maximum(np.ceil(ln - 2.0 * trim), 1).astype(np.int64)
    s = np.nan_to_num(_segment_support_py(gx, gy, A, B, counts, trim, band, tau, cos_min, -1.0),
                      nan=0.0)
    s = np.where(ln > 0, s, 0.0)
    pick, out = [], []
    for k in range(len(owner)):
        if s[k] >= need and (not pick or owner[pick[-1]] != owner[k]):
            pick.append(k)
            out.append(s[k])
    return np.asarray(pick, np.int64), np.asarray(out, np.float64)


def _farthest_facades(tops, runs: dict, free: np.ndarray, vp: np.ndarray, ev: _Evidence,
                      prm: "ShapeParams"):
    """Facades whose bottom is the farthest well-supported position within the vertical
    edges' runs (beyond the paper), for the tops flagged ``free``.

    On the train tiles, of the missed walls that an oracle candidate (the true quad, believed
    by its own edge support) would find and whose top is among the tops but that got no
    candidate, 21 of 28 have a vertical edge run at the top's ends that runs on past the wall's
    bottom (into the cast shadow, along a neighbour's edge or a kerb), often to 1.5-3 times the
    true lean (5 have no run at either end, 2 only runs ending short), and the line facades
    try the leans only where the runs end. Inside the run the bottom is a
    homothetic position with edge support, but so are the window rows and floor lines above
    it, often better supported. A wall ends at the ground, below its last floor line: here the
    bottom is the longest lean (``farthest_step_px`` apart, from the longer run's end down to
    ``facade_min_lean_px``) whose bottom support reaches ``farthest_support_min``; believed by
    ``min(bottom, better run's hit fraction up to it)`` as the line facades, kept above
    ``farthest_belief_min``. :func:`organise` offers only nadir-facing sides of accepted roof
    quads whose line carries no accepted facade (these candidates come after the semantic
    caps): made for every top, or with the line facades before the semantics, they added
    10-20 false facades per true one on train. Weakness: where the wall's own bottom shows
    no edge, the farthest supported position is a window row's or floor line's (a too short
    facade), or, where the run reaches into the ground, a kerb's or a shadow's.

    Returns ``(V, belief, line_id)`` as :func:`_facades`.
    """
    e = np.zeros(0, np.int64)
    empty = np.zeros((0, 4, 2)), np.zeros(0), e
    tid = tops[0]
    if len(tid) == 0 or not runs:
        return empty
    T1, T2 = runs["e1"], runs["e2"]
    d1, d2 = np.hypot(*(vp - T1).T), np.hypot(*(vp - T2).T)
    end1, end2 = runs["end1"], runs["end2"]
    lmax = np.minimum(prm.facade_max_lean_px, 0.5 * np.minimum(d1, d2))
    reach = np.floor(np.minimum(np.maximum(end1, end2 * d1 / d2), lmax)).astype(np.int64)
    lo = int(math.ceil(prm.facade_min_lean_px))
    st = max(int(prm.farthest_step_px), 1)
    cnt = np.where(free, np.maximum(reach - lo, -1) // st + 1, 0)
    own, i = _expand_ranges(np.zeros(len(tid), np.int64), cnt)
    if len(own) == 0:
        return empty
    lean = (reach[own] - st * i).astype(np.float64)   # longest first within each top
    k = 1.0 - lean / d1[own]
    b1 = vp + k[:, None] * (T1[own] - vp)
    b2 = vp + k[:, None] * (T2[own] - vp)
    if prm.facade_size_first:
        ok = _facade_size_ok(T1[own], T2[own], b2, b1, prm)
        own, lean, b1, b2 = own[ok], lean[ok], b1[ok], b2[ok]
        if len(own) == 0:
            return empty
    pick, s_bot = _farthest_bottoms_nb(ev.gx, ev.gy, np.ascontiguousarray(b2),
                                       np.ascontiguousarray(b1), own.astype(np.int64), 2.0,
                                       int(ev.band), float(ev.tau), float(ev.cos_min),
                                       float(prm.farthest_support_min))
    own, lean = own[pick], lean[pick]
    # The farthest position whose bottom reaches the floor lies at the outer edge of the
    # band of positions that see the bottom edge (evidence_band_px and the gradient's blur
    # widen it): the bottom goes to the middle of the best-supported positions (1 px steps)
    # from there back by 2 bands and a step.
    j = np.arange(2 * max(int(ev.band), 1) + st)
    lj = np.maximum(lean[:, None] - j[None, :], prm.facade_min_lean_px)
    kj = 1.0 - lj / d1[own][:, None]
    sj = np.nan_to_num(ev.support((vp + kj[..., None] * (T2[own][:, None] - vp)).reshape(-1, 2),
                                  (vp + kj[..., None] * (T1[own][:, None] - vp)).reshape(-1, 2)),
                       nan=0.0).reshape(lj.shape)
    top_s = sj >= sj.max(axis=1, keepdims=True) - 1e-9
    lean = (lj * top_s).sum(axis=1) / top_s.sum(axis=1)
    k = 1.0 - lean / d1[own]
    b1 = vp + k[:, None] * (T1[own] - vp)
    b2 = vp + k[:, None] * (T2[own] - vp)
    s_bot = np.nan_to_num(ev.support(b2, b1), nan=0.0)
    # Vertical support up to the bottom as in _hang_facades (the better of the two runs).
    l2 = np.maximum(lean * d2[own] / d1[own], 1.0)
    s_v1 = np.where(end1[own] > 0, runs["nh1"][own] / np.maximum(lean, end1[own]), 0.0)
    s_v2 = np.where(end2[own] > 0, runs["nh2"][own] / np.maximum(l2, end2[own]), 0.0)
    bel = np.minimum(s_bot, np.maximum(s_v1, s_v2))
    ok = bel > max(prm.evidence_belief_min, prm.farthest_belief_min)
    V = np.stack([T1[own], T2[own], b2, b1], axis=1)[ok]
    return V, bel[ok], tid[own[ok]]


def _free_roof_tops(L: _Lines, tops, V: np.ndarray, lines4: np.ndarray, source: np.ndarray,
                    alive: np.ndarray, facade: np.ndarray, vp: np.ndarray,
                    prm: "ShapeParams") -> np.ndarray:
    """Per top of ``tops``: whether its line is a nadir-facing side of an accepted roof
    (horizontal) quad and carries no accepted facade (for :func:`_farthest_facades`). A side
    faces the nadir when the vanishing point lies beyond it, away from the quad's interior:
    only there does a wall show under it."""
    tid = tops[0]
    has = np.zeros(len(L), bool)
    d = np.flatnonzero(alive & facade)
    if len(d):
        _, _, dl, _ = _donor_leans(V[d], lines4[d], source[d], vp, prm)
        has[dl[dl >= 0]] = True
    r = np.flatnonzero(alive & ~facade)
    r4 = lines4[r]
    roof = np.zeros(len(L), bool)
    roof[r4[(r4 >= 0) & _sides_facing(V[r], vp)]] = True
    return roof[tid] & ~has[tid]


def _border_hits(E: np.ndarray, R: np.ndarray, shape) -> np.ndarray:
    """(N, 4) distance t > 0 at which each ray ``E + t R`` (R unit) meets the line of each
    tile border (0 left x = -0.5, 1 top y = -0.5, 2 right x = w - 0.5, 3 bottom y = h - 0.5;
    inf when it does not); the ray leaves the tile at the smallest."""
    h, w = shape
    bound = np.array([-0.5, -0.5, w - 0.5, h - 0.5])
    coord = np.array([0, 1, 0, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (bound[None, :] - E[:, coord]) / R[:, coord]
    return np.where(np.isfinite(t) & (t > 0), t, np.inf)


def _border_facades(L: _Lines, vp: np.ndarray, dev: np.ndarray, ev: _Evidence,
                    prm: "ShapeParams"):
    """Facades whose top (the roof edge) lies beyond the tile border (beyond the paper).

    A tall wall near the border whose roof is outside the tile shows only its bottom (the
    ground line), its two vertical edges running into the border and the border itself. None
    of the other steps can make it: they all hang a facade *down* from a top. Here every
    horizontal line whose two rays away from the vanishing point meet one border's line within
    ``facade_max_lean_px`` is taken as a bottom (also extended along its edge evidence by up
    to ``border_facade_extend_px``, and its ends shifted by up to
    ``border_facade_end_search_px`` to find the vertical edges); the ray runs of the
    facades' kernel (:func:`_ray_runs_nb`, run from the bottom's ends upwards) must begin at
    the bottom and reach the border (a run ending earlier is a wall's top inside the tile,
    which :func:`_facades` handles). The belief is ``min(bottom support, verticals)``, the
    verticals' supports (hits over the in-tile length) combined by ``border_facade_sides``;
    the top, on the border, needs no support (``evidence_border_px``) and with
    ``border_top_attached`` no roof. Returns ``(V, belief)``: V (F, 4, 2) ordered top (on
    the border, vertex 0 -> 1), vertical, bottom, vertical; the facades carry no line id.
    """
    empty = np.zeros((0, 4, 2)), np.zeros(0)
    ids = np.flatnonzero(L.valid & (L.length >= prm.facade_min_top_px)
                         & (dev >= prm.facade_horizontal_min_deg))
    if len(ids) == 0:
        return empty
    # Only lines whose mid-point's ray away from the vanishing point meets the border within
    # reach can be the bottom of such a wall (cheap: most lines of a tile are far from it).
    Rm = L.mid[ids] - vp
    dm = np.hypot(Rm[:, 0], Rm[:, 1])
    tm = _border_hits(L.mid[ids], Rm / np.maximum(dm, 1e-12)[:, None], ev.shape).min(axis=1)
    ids = ids[tm <= np.minimum(prm.facade_max_lean_px, 0.5 * dm) + prm.border_facade_extend_px]
    if len(ids) == 0:
        return empty
    if prm.border_facade_vline_px > 0:
        # Work bound: a wall this tall with both vertical edges supported almost always has a
        # line on one of them, starting near the bottom (a k-d tree query of the vertical
        # lines' lower ends; the rays are followed only from such bottoms).
        vid = np.flatnonzero(L.valid & (L.length >= prm.facade_min_top_px)
                             & (dev <= prm.border_facade_vline_deg))
        if len(vid) == 0:
            return empty
        near1 = np.hypot(*(L.p1[vid] - vp).T) <= np.hypot(*(L.p2[vid] - vp).T)
        low = np.where(near1[:, None], L.p1[vid], L.p2[vid])
        tree = cKDTree(low)
        r = prm.border_facade_vline_px
        d1, _ = tree.query(L.p1[ids], distance_upper_bound=r)
        d2, _ = tree.query(L.p2[ids], distance_upper_bound=r)
        ids = ids[np.isfinite(d1) | np.isfinite(d2)]
        if len(ids) == 0:
            return empty
    e1, e2 = L.p1[ids], L.p2[ids]
    if prm.border_facade_extend_px > 0:
        # The ground line is broken by cars, hedges and shadows more than any other side:
        # each bottom is also tried extended along its own edge evidence (the extended
        # facades' kernel) at both ends.
        n0 = len(ids)
        u = (e2 - e1) / np.maximum(np.hypot(*(e2 - e1).T), 1e-12)[:, None]
        end, _ = _ray_runs_nb(ev.gx, ev.gy, np.ascontiguousarray(np.concatenate([e1, e2])),
                              np.ascontiguousarray(np.concatenate([-u, u])),
                              np.full(2 * n0, int(prm.border_facade_extend_px), np.int64),
                              int(ev.band), float(ev.tau), float(ev.cos_min),
                              int(prm.facade_start_px), 0.6, int(prm.facade_gap_px))
        ext = np.maximum(end, 0).astype(np.float64)
        grow = (ext[:n0] > 0) | (ext[n0:] > 0)
        e1 = np.concatenate([e1, (e1 - ext[:n0, None] * u)[grow]])
        e2 = np.concatenate([e2, (e2 + ext[n0:, None] * u)[grow]])
        ids = np.r_[ids, ids[grow]]
    d1, d2 = np.hypot(*(e1 - vp).T), np.hypot(*(e2 - vp).T)
    R1 = (e1 - vp) / np.maximum(d1, 1e-12)[:, None]
    R2 = (e2 - vp) / np.maximum(d2, 1e-12)[:, None]
    h1, h2 = _border_hits(e1, R1, ev.shape), _border_hits(e2, R2, ev.shape)
    # The top is closed on the border both rays reach first (one ray may leave the tile a
    # few px earlier through the adjacent border: the vertex then lies just outside the tile,
    # and the runs are judged up to where each ray really leaves it).
    b = np.argmin(np.maximum(h1, h2), axis=1)
    r = np.arange(len(ids))
    t1, t2 = h1[r, b], h2[r, b]
    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
    # Near the nadir facades do not show (as in _facades); a wall's image height is bounded.
    lmax = np.minimum(prm.facade_max_lean_px, 0.5 * np.minimum(d1, d2))
    ok = (lo >= prm.facade_min_lean_px) & (hi <= lmax)
    if not ok.any():
        return empty
    e1, e2, R1, R2, t1, t2 = e1[ok], e2[ok], R1[ok], R2[ok], t1[ok], t2[ok]
    n = len(e1)
    # Lines stop short of the corners (or overshoot them): each end is also tried shifted
    # along the line (as in _hang_facades), by up to border_facade_end_search_px. To bound the
    # work, the shift is chosen on the runs' start windows alone (facade_start_px samples; the
    # most hits, on ties the smaller shift), and only that ray is followed to the border.
    u = (e2 - e1) / np.maximum(np.hypot(*(e2 - e1).T), 1e-12)[:, None]
    shifts = _symmetric_steps(prm.border_facade_end_search_px, max(int(ev.band), 1))
    ns = len(shifts)
    S = np.concatenate([e1[:, None, :] - shifts[None, :, None] * u[:, None, :],
                        e2[:, None, :] + shifts[None, :, None] * u[:, None, :]]).reshape(-1, 2)
    R = S - vp
    R = R / np.maximum(np.hypot(R[:, 0], R[:, 1]), 1e-12)[:, None]
    floor = max(prm.evidence_belief_min, prm.border_facade_belief_min)

    def runs(S, R, lm):
        # In the order of the rays' 64 px start cells (as in _hang_facades: shared cache rows).
        c = np.floor(S / 64.0).astype(np.int64)
        o = np.argsort(c[:, 1] * (1 << 20) + c[:, 0], kind="stable")
        eo, ho = _ray_runs_nb(ev.gx, ev.gy, np.ascontiguousarray(S[o]), np.ascontiguousarray(R[o]),
                              np.ascontiguousarray(np.asarray(lm, np.int64)[o]), int(ev.band),
                              float(ev.tau), float(ev.cos_min), int(prm.facade_start_px), 0.6,
                              int(prm.facade_gap_px))
        end, nh = np.empty_like(eo), np.empty_like(ho)
        end[o], nh[o] = eo, ho
        return end, nh

    end, nhit = runs(S, R, np.full(len(S), int(prm.facade_start_px)))
    score = np.where(end > 0, nhit, -1).reshape(-1, ns)
    best = np.argmax(score, axis=1)
    started = score[np.arange(2 * n), best] >= 0
    pick = np.arange(2 * n) * ns + best
    S, R = S[pick], R[pick]
    Hs = _border_hits(S, R, ev.shape)
    T = Hs.min(axis=1)  # where each ray leaves the tile
    lm = np.ceil(T).astype(np.int64)
    # Each end's run, followed to the border only where the other end can still pass (with
    # 'min' the first end's run must, with 'max' either may).
    sv = np.zeros(2 * n)
    need = started.copy()
    if prm.border_facade_reach_px > 0:
        # A run reaching the border has hits in its last border_facade_reach_px: the window
        # there is looked at first (a cheap test; most rays from a horizontal line near the
        # border never get there).
        k = np.flatnonzero(need)
        wlen = np.minimum(prm.border_facade_reach_px, lm[k])
        end, _ = runs(S[k] + (T[k] - wlen)[:, None] * R[k], R[k], wlen)
        need[k[end <= 0]] = False
    if prm.border_facade_sides == "min":
        need &= np.r_[started[n:], started[:n]]
    for half in (slice(0, n), slice(n, 2 * n)):
        k = np.flatnonzero(need[half]) + half.start
        if len(k) == 0:
            continue
        end, nhit = runs(S[k], R[k], lm[k])
        # A run reaches the border when its last hit lies within border_facade_reach_px of it.
        reach = (end > 0) & (end >= lm[k] - prm.border_facade_reach_px)
        sv[k] = np.where(reach, nhit / np.maximum(T[k], 1.0), 0.0)
        if prm.border_facade_sides == "min" and half.start == 0:
            need[n:] &= sv[:n] > floor
    bsel = np.r_[b[ok], b[ok]]
    tb = Hs[np.arange(2 * n), bsel]  # to the chosen border's line (the top's vertices)
    e1, e2, R1, R2, t1, t2 = S[:n], S[n:], R[:n], R[n:], tb[:n], tb[n:]
    s_v = sv.reshape(2, n)
    s_v = s_v.min(axis=0) if prm.border_facade_sides == "min" else s_v.max(axis=0)
    okt = np.isfinite(t1) & np.isfinite(t2)
    s_v = np.where(okt, s_v, 0.0)
    t1, t2 = np.where(okt, t1, 0.0), np.where(okt, t2, 0.0)
    ok = s_v > floor
    if not ok.any():
        return empty
    e1, e2, R1, R2, t1, t2, s_v = e1[ok], e2[ok], R1[ok], R2[ok], t1[ok], t2[ok], s_v[ok]
    b1 = e1 + t1[:, None] * R1
    b2 = e2 + t2[:, None] * R2
    s_b = np.nan_to_num(ev.support_above(e1, e2, floor), nan=0.0)
    V = np.stack([b2, b1, e1, e2], axis=1)
    bel = np.minimum(s_v, s_b)
    return V[bel > floor], bel[bel > floor]


@numba.njit(cache=True, nogil=True)
def _joint_support_nb(gx, gy, SA, SB, w, s0, ns, t, vp, trim, band, tau, c2, need, strict):
    # pragma: no cover - compiled; see _roof_leans_py
    # Length-weighted edge support of the bottoms of sides s0 .. s0 + ns (each side SA -> SB
    # scaled about vp by 1 - t, sampled B -> A as Evidence.support does, 0 outside the
    # image); sampling stops once the score cannot reach `need` (cannot exceed it when
    # `strict`), returning -1 then.
    W = 0.0
    for i in range(s0, s0 + ns):
        W += w[i]
    done = 0.0
    rest = W
    k = 1.0 - t
    for i in range(s0, s0 + ns):
        rest -= w[i]
        ax = vp[0] + k * (SB[i, 0] - vp[0])
        ay = vp[1] + k * (SB[i, 1] - vp[1])
        bx = vp[0] + k * (SA[i, 0] - vp[0])
        by = vp[1] + k * (SA[i, 1] - vp[1])
        # What this side must reach for the whole to reach `need`, with 1e-9 of slack for
        # rounding (scores closer than that to `need` count as ties: they do not beat it).
        if i == s0 + ns - 1:
            rest = 0.0
        ni = (need * W - done - rest) / w[i]
        if strict:
            s = _support_bounded(gx, gy, ax, ay, bx, by, trim, band, tau, c2, ni + 1e-9, True)
            if s <= ni + 1e-9:
                return -1.0
        else:
            s = _support_bounded(gx, gy, ax, ay, bx, by, trim, band, tau, c2, ni - 1e-9, False)
            if s < ni - 1e-9:
                return -1.0
        done += w[i] * s
    return done / W


@numba.njit(cache=True, nogil=True)
def _roof_leans_nb(gx, gy, SA, SB, w, first, nside, cfirst, ncand, tc, vp, trim, band, tau,
                   cos_min, floor):  # pragma: no cover - compiled; checked against _roof_leans_py
    # Per roof r (sides first[r] .. + nside[r], candidate ratios tc[cfirst[r] .. + ncand[r]]
    # in decreasing order): the candidate of largest joint bottom support above `floor`, on
    # ties the first (the longest lean); each candidate is sampled only while it can beat the
    # best so far (by more than 1e-9: closer scores are ties).
    # Returns (index into tc or -1, score).
    n = len(first)
    pick = np.full(n, -1, np.int64)
    score = np.full(n, -1.0)
    c2 = cos_min * cos_min
    for r in range(n):
        best = floor
        bj = -1
        for j in range(cfirst[r], cfirst[r] + ncand[r]):
            s = _joint_support_nb(gx, gy, SA, SB, w, first[r], nside[r], tc[j], vp, trim, band,
                                  tau, c2, max(best, 0.0), bj >= 0 or floor >= 0.0)
            if s > best:
                best = s
                bj = j
        pick[r] = bj
        score[r] = best
    return pick, score


def _roof_leans_py(gx, gy, SA, SB, w, first, nside, cfirst, ncand, tc, vp, trim, band, tau,
                   cos_min, floor):
    """Reference for :func:`_roof_leans_nb`: exact joint supports of every candidate (numpy
    sampling), then the first maximum per roof."""
    vp = np.asarray(vp, np.float64)
    pick = np.full(len(first), -1, np.int64)
    score = np.full(len(first), -1.0)
    for r in range(len(first)):
        sl = slice(first[r], first[r] + nside[r])
        best, bj = -1.0, -1
        for j in range(cfirst[r], cfirst[r] + ncand[r]):
            A = vp + (1.0 - tc[j]) * (SB[sl] - vp)
            B = vp + (1.0 - tc[j]) * (SA[sl] - vp)
            ln = np.hypot(*(B - A).T)
            m = np.maximum(np.ceil(ln - 2.0 * trim), 1).astype(np.int64)
            s = np.nan_to_num(_segment_support_py(gx, gy, A, B, m, trim, band, tau, cos_min,
                                                  -1.0), nan=0.0)
            v = float(np.sum(w[sl] * np.where(ln > 0, s, 0.0)) / np.sum(w[sl]))
            if (bj < 0 and (floor < 0 or v > floor + 1e-9)) or (bj >= 0 and v > best + 1e-9):
                best, bj = v, j  # (1e-9: the kernel's slack for rounding)
        pick[r], score[r] = bj, best
    return pick, score


def _roof_walls(VR: np.ndarray, roof_ok: np.ndarray, lines4R: np.ndarray, V: np.ndarray,
                donor: np.ndarray, lines4: np.ndarray, source: np.ndarray, vp: np.ndarray,
                ev: _Evidence, prm: "ShapeParams"):
    """Walls hung from the roof candidates' sides with one lean per roof (beyond the paper).

    Under the camera of CONVENTIONS.md every wall of a flat-roofed building ends on the ground,
    so the bottoms of all its visible walls are the roof outline's homothety about the
    vanishing point with ONE ratio ``k = 1 - t`` (the lean at a point P is ``t |P - vp|``); the
    visible walls hang from the roof sides with the vanishing point on their outer side. The
    line facades need a line on the top, and a roof closed by complementation (or whose edge
    line is broken) has none on some sides; but the roof itself is a candidate. For each
    horizontal candidate in ``roof_ok`` (geometry and edge support passed; with
    ``roof_wall_roofs`` 'all' also those the semantic caps hold back for lack of a facade):

    * sides that an accepted facade already hangs from (``roof_wall_donors``: its top is the
      side's line, or lies along the side) need no wall, and that facade gives the roof's
      lean (candidates within +-``shared_search_px`` at the farthest visible corner);
    * otherwise the vertical edges hanging from the visible sides' ends are followed along
      their edge evidence (the ray-run kernel of the line facades) and where each ends is a
      candidate lean (+-``roof_wall_search_px``);
    * of a roof's candidates, the one with the best length-weighted edge support of all its
      visible sides' bottoms (above ``roof_wall_joint_min``) wins, on ties the longest lean
      (window rows are parallel to the bottom, the ground line is the lowest):
      :func:`_roof_leans_nb`.

    Each visible side then gives a wall believed by ``min(bottom, better vertical edge)`` of
    edge support, as the line facades are (on tuning, the bottom alone, or ``max(bottom, worse
    vertical)``, gave 0.09-0.10 less recall: walls of false roofs displace true facades in the
    conflicts; a joint search over the whole lean range at 1 px steps found 0.006 more recall,
    candidates from lines parallel to the sides 0.001, each at 10-20x the time).

    Returns ``(V, belief, line_id, held)``: the walls (top first, clockwise), their beliefs,
    the roof side's line id (-1 for a synthetic side) and, per candidate of ``VR``, whether a
    facade or a wall with a belief above ``evidence_belief_min`` hangs from it (the roof is
    then attached).
    """
    e = np.zeros(0, np.int64)
    held = np.zeros(len(VR), bool)
    empty = np.zeros((0, 4, 2)), np.zeros(0), e, held
    R = np.flatnonzero(roof_ok)
    if len(R) == 0:
        return empty
    _, horiz, _ = _quad_classes(VR[R], vp, prm.facade_ray_tolerance_deg)
    R = R[horiz]
    if len(R) == 0:
        return empty
    Q = VR[R]
    A, B = Q, np.roll(Q, -1, axis=1)
    mid = 0.5 * (A + B)
    d = B - A
    ln = np.hypot(d[..., 0], d[..., 1])
    nrm = np.stack([-d[..., 1], d[..., 0]], axis=-1) / np.maximum(ln, 1e-12)[..., None]
    nrm *= np.sign(np.sum(nrm * (mid - Q.mean(axis=1)[:, None]), axis=-1))[..., None]
    dA = np.hypot(*(A - vp).transpose(2, 0, 1))
    dB = np.hypot(*(B - vp).transpose(2, 0, 1))
    # Visible sides: the vanishing point beyond them (seen from the roof), long enough, not on
    # a ray (a wall seen edge-on).
    vis = (np.sum(nrm * (vp - mid), axis=-1) > 0) & (ln >= prm.facade_min_top_px)
    vis &= _ray_deviation_deg(mid.reshape(-1, 2), d.reshape(-1, 2), vp).reshape(-1, 4) \
        >= prm.facade_horizontal_min_deg
    # The lean range (as for the line facades): t * dmin >= facade_min_lean_px, t * dmax <=
    # facade_max_lean_px and never beyond half-way to the vanishing point.
    dmax = np.where(vis, np.maximum(dA, dB), 0.0).max(axis=1)
    dmin = np.where(vis, np.minimum(dA, dB), np.inf).min(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        tlo = prm.facade_min_lean_px / dmin
        thi = np.minimum(prm.facade_max_lean_px / dmax, 0.5)
        ok = vis.any(axis=1) & (thi >= tlo)
    R, A, B, ln, vis, dmax, tlo, thi = R[ok], A[ok], B[ok], ln[ok], vis[ok], dmax[ok], \
        tlo[ok], thi[ok]
    if len(R) == 0:
        return empty
    # Sides already carrying an accepted facade need no wall; a roof with one has its lean.
    r0, k0 = np.nonzero(vis)
    if prm.roof_wall_donors == "lines":
        sd, dt = _sides_with_donor_lines(lines4R[R[r0], k0], V, donor, lines4, source, vp, prm)
    else:
        sd, dt = _sides_with_donors(A[r0, k0], B[r0, k0], V, donor, lines4, source, vp, prm)
    vis[r0[sd], k0[sd]] = False
    tdon = np.full(len(R), np.nan)
    tdon[r0[sd]] = dt  # (any one of them: a roof's facades share the lean)
    c = np.isfinite(tdon)
    held[R[c]] = True
    ok = vis.any(axis=1)
    R, A, B, ln, vis, dmax, tlo, thi, tdon, c = R[ok], A[ok], B[ok], ln[ok], vis[ok], \
        dmax[ok], tlo[ok], thi[ok], tdon[ok], c[ok]
    if len(R) == 0:
        return np.zeros((0, 4, 2)), np.zeros(0), e, held
    # Candidate leans as ratios t = j / dmax, j integer (1 px steps at the farthest corner).
    r, k = np.nonzero(vis)  # row-major: each roof's sides are consecutive
    SA, SB = A[r, k], B[r, k]
    # (offsets in steps of the evidence band's half-width, ``roof_wall_step``: a bottom moved
    # by less is seen by the same edge pixels)
    st = max(int(ev.band), 1) if prm.roof_wall_step == "band" else 1
    offS = _symmetric_steps(prm.shared_search_px, st)
    cr = [np.repeat(np.flatnonzero(c), len(offS))]
    cj = [(np.round(tdon[c] * dmax[c])[:, None] + offS[None, :]).ravel()]
    # Roofs without a facade: the vertical edges hanging from the visible sides' ends.
    on = ~c[r]
    kv = _unique_int(np.r_[r[on] * 4 + k[on], r[on] * 4 + (k[on] + 1) % 4])  # corners, once
    er = kv // 4
    E = A[er, kv % 4]
    dE = np.hypot(*(vp - E).T)
    Ru = (vp - E) / np.maximum(dE, 1e-12)[:, None]
    end, _ = _ray_runs_nb(ev.gx, ev.gy, np.ascontiguousarray(E), np.ascontiguousarray(Ru),
                          np.floor(thi[er] * dE).astype(np.int64), int(ev.band), float(ev.tau),
                          float(ev.cos_min), int(prm.facade_start_px), 0.6,
                          int(prm.facade_gap_px))
    f = end >= prm.facade_min_lean_px
    offG = _symmetric_steps(prm.roof_wall_search_px, st)
    cr.append(np.repeat(er[f], len(offG)))
    cj.append((np.round(end[f] / dE[f] * dmax[er[f]])[:, None] + offG[None, :]).ravel())
    cr, cj = np.concatenate(cr).astype(np.int64), np.concatenate(cj).astype(np.int64)
    m = (cj >= np.ceil(tlo * dmax - 1e-9)[cr]) & (cj <= np.floor(thi * dmax + 1e-9)[cr])
    # Unique, by roof, j decreasing (the kernel keeps the first of equal scores: the longest).
    key = _unique_int(cr[m] * (1 << 20) + ((1 << 20) - 1 - cj[m]))
    cr = key >> 20
    tc = ((1 << 20) - 1 - (key & ((1 << 20) - 1))) / dmax[cr]
    first = np.searchsorted(r, np.arange(len(R))).astype(np.int64)
    nside = np.bincount(r, minlength=len(R)).astype(np.int64)
    cfirst = np.searchsorted(cr, np.arange(len(R))).astype(np.int64)
    ncand = np.bincount(cr, minlength=len(R)).astype(np.int64)
    pick, _ = _roof_leans_nb(ev.gx, ev.gy, np.ascontiguousarray(SA), np.ascontiguousarray(SB),
                             np.ascontiguousarray(ln[r, k]), first, nside, cfirst, ncand,
                             np.ascontiguousarray(tc, np.float64),
                             np.ascontiguousarray(vp, np.float64), 2.0, int(ev.band),
                             float(ev.tau), float(ev.cos_min), float(prm.roof_wall_joint_min))
    found = pick >= 0
    w = np.flatnonzero(found[r])
    if len(w) == 0:
        return np.zeros((0, 4, 2)), np.zeros(0), e, held
    # The walls of the chosen lean.
    r, k, a, b = r[w], k[w], SA[w], SB[w]
    kk = 1.0 - tc[pick[r]]
    ba = vp + kk[:, None] * (a - vp)
    bb = vp + kk[:, None] * (b - vp)
    # Only beliefs above evidence_belief_min are kept: supports exact above it suffice, and
    # the verticals matter only where the bottom passes.
    floor = prm.evidence_belief_min
    s_bot = np.nan_to_num(ev.support_above(bb, ba, floor), nan=0.0)
    p = s_bot > floor
    s_v = np.zeros(len(w))
    s_v[p] = np.maximum(np.nan_to_num(ev.support_above(a[p], ba[p], floor), nan=0.0),
                        np.nan_to_num(ev.support_above(b[p], bb[p], floor), nan=0.0))
    bel = np.minimum(s_bot, s_v)
    Vn = np.stack([a, b, bb, ba], axis=1)
    # Clockwise with the top first (the output keeps a facade's top side first).
    rev = _shoelace(Vn) < 0
    Vn[rev] = Vn[rev][:, [1, 0, 3, 2]]
    held[R[r[bel > floor]]] = True
    return Vn, bel, lines4R[R[r], k], held


def _sides_with_donor_lines(side_line, V, donor, lines4, source, vp, prm: "ShapeParams"):
    """:func:`_sides_with_donors` by line ids: sides on a line whose accepted facade's top is
    that line (a line facade hangs from the line itself). Returns (side index, t = 1 - k)."""
    e = np.zeros(0, np.int64)
    d = np.flatnonzero(donor)
    if len(d) == 0 or len(side_line) == 0:
        return e, np.zeros(0)
    _, _, dline, dk = _donor_leans(V[d], lines4[d], source[d], vp, prm)
    ok = (dline >= 0) & np.isfinite(dk)
    dline, dk = dline[ok], dk[ok]
    if len(dline) == 0:
        return e, np.zeros(0)
    o = np.argsort(dline, kind="stable")
    dline, dk = dline[o], dk[o]
    j = np.searchsorted(dline, side_line)
    j = np.minimum(j, len(dline) - 1)
    s = np.flatnonzero((side_line >= 0) & (dline[j] == side_line))
    return s, 1.0 - dk[j[s]]


def _sides_with_donors(SA, SB, V, donor, lines4, source, vp, prm: "ShapeParams"):
    """Sides ``SA -> SB`` that an accepted facade (``donor``) hangs from: its top lies within
    ``attach_distance_px`` of the side, at most ``attach_max_angle_deg`` from it, overlapping
    ``attach_min_overlap`` of the shorter (the test of :func:`_attached`). Returns (side
    index, the donor's lean ratio t = 1 - k), one row per side (the first donor found)."""
    e = np.zeros(0, np.int64)
    d = np.flatnonzero(donor)
    if len(d) == 0 or len(SA) == 0:
        return e, np.zeros(0)
    DA, DB, _, dk = _donor_leans(V[d], lines4[d], source[d], vp, prm)
    tol = prm.attach_distance_px
    # Candidate pairs: points every `step` px along both (a donor top overlapping a side has
    # one of its points within step / 2 + tol of one of the side's); one tree-tree query.
    step = 16.0
    def points(P0, P1):
        n = np.maximum(np.ceil(np.hypot(*(P1 - P0).T) / step), 1).astype(np.int64)
        own, j = _expand_ranges(np.zeros(len(n), np.int64), n + 1)
        f = (j / n[own])[:, None]
        return P0[own] + f * (P1[own] - P0[own]), own
    ps, os_ = points(SA, SB)
    pd, od = points(DA, DB)
    sd = cKDTree(ps).sparse_distance_matrix(cKDTree(pd), 0.5 * step + tol,
                                            output_type="ndarray")
    if len(sd) == 0:
        return e, np.zeros(0)
    key = _unique_int(os_[sd["i"]].astype(np.int64) * len(DA) + od[sd["j"]])
    s, f = key // len(DA), key % len(DA)
    a, b = SA[s], SB[s]
    dd = b - a
    ln = np.hypot(dd[:, 0], dd[:, 1])
    u = dd / np.maximum(ln, 1e-12)[:, None]
    n = np.column_stack([-u[:, 1], u[:, 0]])
    td = DB[f] - DA[f]
    tl = np.hypot(td[:, 0], td[:, 1])
    ok = np.abs(_cross(u, td / np.maximum(tl, 1e-12)[:, None])) <= math.sin(
        math.radians(prm.attach_max_angle_deg))
    ok &= (np.abs(_dot(DA[f] - a, n)) <= tol) & (np.abs(_dot(DB[f] - a, n)) <= tol)
    t1, t2 = _dot(DA[f] - a, u), _dot(DB[f] - a, u)
    ov = np.minimum(np.maximum(t1, t2), ln) - np.maximum(np.minimum(t1, t2), 0.0)
    ok &= (ov >= prm.attach_min_overlap * np.minimum(ln, tl)) & np.isfinite(dk[f])
    # The facade hangs on the vanishing point's side (the visible sides face it).
    ok &= np.sign(_dot(V[d[f]].mean(axis=1) - a, n)) == np.sign(_dot(vp - a, n))
    s, f = s[ok], f[ok]
    o = np.lexsort((f, s))
    o = o[np.r_[True, s[o][1:] != s[o][:-1]]] if len(o) else o
    return s[o], 1.0 - dk[f[o]]


def _searched_facades(tops, runs: dict, V: np.ndarray, lines4: np.ndarray, source: np.ndarray,
                      donor: np.ndarray, vp: np.ndarray, ev: _Evidence, prm: "ShapeParams"):
    """Facades under tops with no accepted facade, the lean searched below the vertical edges
    (beyond the paper).

    The line facades try the leans where the vertical edges' runs end (+-facade_search_px);
    where a vertical edge runs on past the wall's bottom (into a shadow, along a neighbour's
    edge, a kerb) that is the wrong one. Here, for tops whose line carries no accepted facade
    after the semantics, every lean from ``facade_min_lean_px`` up to the shorter of the two
    runs (down from the longest in steps of the evidence band's half-width; both vertical
    edges reach the bottom) is a hypothesis, believed by ``min(bottom, both runs' hit
    fractions)``, best per top (on ties the longest lean), kept above
    ``facade_search_belief_min``. On tuning (train seeds, a 0.5 floor), the better vertical
    alone, as for the line facades, gave the same recall at precision 0.375 instead of 0.516
    (strict); per-lean vertical support from prefix counts along both rays, the same recall
    at ~100x the time. The runs
    are those of :func:`_hang_facades` (``runs``): no new ray sampling.

    Returns ``(V, belief, line_id)`` as :func:`_facades`.
    """
    e = np.zeros(0, np.int64)
    empty = np.zeros((0, 4, 2)), np.zeros(0), e
    tid = tops[0]
    if len(tid) == 0 or not runs:
        return empty
    d = np.flatnonzero(donor)
    has = np.zeros(int(max(tid.max(), lines4.max(initial=-1))) + 1, bool)
    if len(d):
        _, _, dline, _ = _donor_leans(V[d], lines4[d], source[d], vp, prm)
        has[dline[dline >= 0]] = True
    t = np.flatnonzero(~has[tid])
    T1, T2 = runs["e1"][t], runs["e2"][t]
    d1, d2 = np.hypot(*(vp - T1).T), np.hypot(*(vp - T2).T)
    end1, end2 = runs["end1"][t], runs["end2"][t]
    f1 = np.where(end1 > 0, runs["nh1"][t] / np.maximum(end1, 1), 0.0)
    f2 = np.where(end2 > 0, runs["nh2"][t] / np.maximum(end2, 1), 0.0)
    lmax = np.minimum(prm.facade_max_lean_px, 0.5 * np.minimum(d1, d2))
    reach = np.floor(np.minimum(np.minimum(end1, end2 * d1 / d2), lmax)).astype(np.int64)
    lo = int(math.ceil(prm.facade_min_lean_px))
    floor = max(prm.evidence_belief_min, prm.facade_search_belief_min)
    s_t = np.minimum(f1, f2)
    # Steps of the evidence band's half-width: a bottom moved by less is seen by the same
    # edge pixels (the longest lean, at the runs' end, is always tried).
    st = max(int(ev.band), 1)
    own, i = _expand_ranges(np.zeros(len(t), np.int64),
                            (np.maximum(reach - lo, -1) // st + 1) * (s_t > floor))
    if len(own) == 0:
        return empty
    lean = reach[own] - st * i
    # (longest first: the bottom is most often near the runs' end, and a good bottom found
    # early lets the kernel stop sampling the others sooner; the choice is the same)
    lf = lean.astype(np.float64)
    k = 1.0 - lf / d1[own]
    b1 = vp + k[:, None] * (T1[own] - vp)
    b2 = vp + k[:, None] * (T2[own] - vp)
    pick, bel = _best_bottoms_nb(ev.gx, ev.gy, np.ascontiguousarray(b2), np.ascontiguousarray(b1),
                                 own.astype(np.int64), np.ascontiguousarray(s_t[own]),
                                 np.ascontiguousarray(lf), 2.0, int(ev.band), float(ev.tau),
                                 float(ev.cos_min), float(floor))
    Vn = np.stack([T1[own[pick]], T2[own[pick]], b2[pick], b1[pick]], axis=1)
    return Vn, bel, tid[t[own[pick]]]


def _extended_facades(V: np.ndarray, lines4: np.ndarray, source: np.ndarray,
                      accepted: np.ndarray, vp: np.ndarray, ev: _Evidence, prm: "ShapeParams"):
    """Accepted facades with their top extended along its line (beyond the paper).

    A roof edge is often extracted over part of its length only (a tree, a shadow or a
    same-coloured neighbour breaks it for longer than ``facade_top_gap_px``), and the facade
    hung from it is then too narrow. From each end of an accepted facade's top, the edge
    evidence of the top's direction is followed outwards (the ray-run kernel: it must start
    within ``facade_start_px``, gaps up to ``facade_gap_px``) for up to ``facade_extend_px``;
    the facade with the extended top and the same homothety ratio (the same lean) is a further
    candidate, believed by its own bottom and vertical edge support like any facade. The
    narrower one then falls to the facade outer-contour rule when this one is accepted.

    Returns ``(V, belief, line_id)`` as :func:`_facades`.
    """
    e = np.zeros(0, np.int64)
    empty = np.zeros((0, 4, 2)), np.zeros(0), e
    d = np.flatnonzero(accepted)
    if len(d) == 0 or prm.facade_extend_px <= 0:
        return empty
    A, B, tl, k = _donor_leans(V[d], lines4[d], source[d], vp, prm)
    ok = np.isfinite(k) & (k > 0) & (k < 1)
    A, B, tl, k = A[ok], B[ok], tl[ok], k[ok]
    n = len(k)
    if n == 0:
        return empty
    u = B - A
    u = u / np.maximum(np.hypot(u[:, 0], u[:, 1]), 1e-12)[:, None]
    S = np.ascontiguousarray(np.concatenate([A, B]))
    R = np.ascontiguousarray(np.concatenate([-u, u]))
    lmax = np.full(2 * n, int(prm.facade_extend_px), np.int64)
    end, _ = _ray_runs_nb(ev.gx, ev.gy, S, R, lmax, int(ev.band), float(ev.tau),
                          float(ev.cos_min), int(prm.facade_start_px), 0.6,
                          int(prm.facade_gap_px))
    ext = np.maximum(end, 0).astype(np.float64)
    eA, eB = ext[:n], ext[n:]
    ok = (eA >= prm.facade_start_px) | (eB >= prm.facade_start_px)
    A2 = A - eA[:, None] * u
    B2 = B + eB[:, None] * u
    A2, B2, tl, k = A2[ok], B2[ok], tl[ok], k[ok]
    if len(k) == 0:
        return empty
    bA = vp + k[:, None] * (A2 - vp)
    bB = vp + k[:, None] * (B2 - vp)
    w = prm.facade_vertical_weight
    if w == 1.0:
        # min(bottom, better vertical) is kept only above evidence_belief_min: supports exact
        # above it (some value <= it otherwise) leave the kept beliefs exact; the verticals
        # only where the bottom passes.
        floor = prm.evidence_belief_min
        s_bot = np.nan_to_num(ev.support_above(bB, bA, floor), nan=0.0)
        s_vA = np.zeros(len(k))
        s_vB = np.zeros(len(k))
        p = s_bot > floor
        s_vA[p] = np.nan_to_num(ev.support_above(A2[p], bA[p], floor), nan=0.0)
        s_vB[p] = np.nan_to_num(ev.support_above(B2[p], bB[p], floor), nan=0.0)
    else:
        s_bot = np.nan_to_num(ev.support(bB, bA), nan=0.0)
        s_vA = np.nan_to_num(ev.support(A2, bA), nan=0.0)
        s_vB = np.nan_to_num(ev.support(B2, bB), nan=0.0)
    bel = np.minimum(s_bot, w * np.maximum(s_vA, s_vB) + (1 - w) * np.minimum(s_vA, s_vB))
    return np.stack([A2, B2, bB, bA], axis=1), bel, tl


def _place_complements(V: np.ndarray, bel: np.ndarray, lines4: np.ndarray,
                       source: np.ndarray, alive: np.ndarray, ev: _Evidence,
                       prm: "ShapeParams") -> np.ndarray:
    """Synthetic sides moved to their best edge support (beyond the paper).

    A complemented parallelogram's fourth side is placed at the longer arm's reach
    (:func:`_complement`), a guess that is often a few px off the real edge (arms overshoot
    into a parapet's shadow or stop short at a roof fixture), and its edge support then caps
    the belief. With the image, the side is slid along the arms, parallel to the base, within
    +-``complement_search_px`` (1 px steps) to where its edge support is highest (on ties the
    smallest move). Only synthetic sides (3, vertex 3 -> 0) of complemented, non-absorbed,
    still acceptable parallelograms move. Returns the new vertices.
    """
    R = prm.complement_search_px
    c = np.flatnonzero(alive & (source == SOURCE_COMPLEMENTED) & (lines4[:, 3] < 0)
                       & (bel > prm.evidence_belief_min))
    if (R <= 0 and prm.complement_reach_px <= 0) or len(c) == 0:
        return V
    Q = V[c]
    base = Q[:, 2] - Q[:, 1]
    nb = np.column_stack([-base[:, 1], base[:, 0]])
    nb /= np.maximum(np.hypot(nb[:, 0], nb[:, 1]), 1e-12)[:, None]
    nb *= np.sign(_dot(nb, Q[:, 3] - Q[:, 2]))[:, None]  # into the U, towards the side
    ua = Q[:, 0] - Q[:, 1]
    uc = Q[:, 3] - Q[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        ua = ua / _dot(nb, ua)[:, None]  # moves 1 px away from the base per unit
        uc = uc / _dot(nb, uc)[:, None]
    steps = _symmetric_steps(R, 1)
    own = np.repeat(np.arange(len(c)), len(steps))
    dl = np.tile(steps, len(c))
    h = _dot(nb, Q[:, 3] - Q[:, 2])[own] + dl
    ok = np.isfinite(ua).all(axis=1)[own] & np.isfinite(uc).all(axis=1)[own]
    ok &= h >= prm.corner_min_side_px
    own, dl = own[ok], dl[ok]
    if len(own) == 0:
        return V
    A = Q[own, 3] + dl[:, None] * uc[own]
    B = Q[own, 0] + dl[:, None] * ua[own]
    floor = prm.evidence_belief_min
    if len(steps) > 1:
        sup = np.nan_to_num(ev.support(A, B), nan=1.0)
    else:  # only "does it pass?" matters
        sup = np.nan_to_num(ev.support_above(A, B, floor), nan=1.0)
    o = np.lexsort((np.abs(dl), -sup, own))
    o = o[np.r_[True, own[o][1:] != own[o][:-1]]]
    V = V.copy()
    V[c[own[o]], 3] = A[o]
    V[c[own[o]], 0] = B[o]
    # Still unsupported: the arms were truncated (occlusion, shadows, low contrast: on tuning
    # the real side lay 13-77 px beyond the longer arm's reach); the side is swept outwards
    # to the first position where an edge supports it, up to complement_reach_px.
    bad = sup[o] <= floor
    if prm.complement_reach_px > 0 and bad.any():
        k = own[o][bad]
        steps = np.full(len(k), int(prm.complement_reach_px), np.int64)
        # Steps of the band's half-width: a side moved by less is seen by the same pixels.
        st = max(int(ev.band), 1)
        s = _sweep_side_nb(ev.gx, ev.gy, np.ascontiguousarray(Q[k, 3]),
                           np.ascontiguousarray(Q[k, 0]), np.ascontiguousarray(uc[k]),
                           np.ascontiguousarray(ua[k]), steps, 2.0, int(ev.band),
                           float(ev.tau), float(ev.cos_min), 8,
                           max(floor, prm.complement_reach_support), st)
        f = s > 0
        k, s = k[f], s[f].astype(np.float64)
        # The sweep stops where the edge first enters the band (evidence_band_px short of
        # it): the side goes to the middle of the run of best support that follows.
        span = np.arange(1 - st, 2 * int(ev.band) + 3, dtype=np.float64)
        kk = np.repeat(k, len(span))
        ss = (s[:, None] + span[None, :]).ravel()
        # Only the best support and those within 1e-9 of it matter: each position is sampled
        # only while it can still reach the best so far (_group_max_support_nb).
        sup2 = _group_max_support_nb(
            ev.gx, ev.gy, np.ascontiguousarray(Q[kk, 3] + ss[:, None] * uc[kk]),
            np.ascontiguousarray(Q[kk, 0] + ss[:, None] * ua[kk]), len(span), 2.0,
            int(ev.band), float(ev.tau), float(ev.cos_min), 1e-9)
        sup2 = sup2.reshape(len(k), len(span))
        best = sup2.max(axis=1, keepdims=True)
        at = sup2 >= best - 1e-9
        first = np.argmax(at, axis=1)
        run = np.cumprod(at[:, ::-1][:, ::-1] | (np.arange(len(span))[None, :] < first[:, None]),
                         axis=1)  # ones up to the end of the first run of best support
        last = run.sum(axis=1) - 1
        s = s + 0.5 * (first + last)
        V[c[k], 3] = Q[k, 3] + s[:, None] * uc[k]
        V[c[k], 0] = Q[k, 0] + s[:, None] * ua[k]
    return V


def _parallel_rule(prm: "ShapeParams"):
    """The ``parallel`` argument of :func:`_quad_classes` from the parameters (None: off)."""
    if prm.parallel_sides_fraction <= 0:
        return None
    return prm.parallel_sides_fraction, prm.parallel_sides_min_deg


def _quad_classes(V: np.ndarray, vp: np.ndarray, tol_deg: float,
                  parallel: tuple[float, float] | None = None):
    """Facade-like (two opposite sides on rays to the vanishing point, the other two not) and
    horizontal (no side on a ray) quads; the index (0 or 1) of a facade's first vertical side.

    ``parallel = (fraction, min_deg)``: a pair of opposite sides whose rays through their
    midpoints meet at the vanishing point at an angle of at least ``min_deg`` but which are
    parallel within ``fraction`` of that angle is no pair of verticals (they would converge to
    the vanishing point), whatever their deviation from the rays: a roof side running along
    the rays, with the opposite side parallel to it, is a roof's, not a wall's (beyond the
    paper; the ray tolerance alone made such roofs facades or "mixed" quads)."""
    B = np.roll(V, -1, axis=1)
    vert = _ray_deviation_deg(0.5 * (V + B), B - V, vp) <= tol_deg
    if parallel is not None and len(V):
        frac, min_deg = parallel
        d = B - V
        m = 0.5 * (V + B)
        r = vp - m
        for k in (0, 1):
            da, db = d[:, k], d[:, k + 2]
            with np.errstate(invalid="ignore", divide="ignore"):
                cs = np.abs(_dot(da, db)) / (np.hypot(*da.T) * np.hypot(*db.T))
                cv = _dot(r[:, k], r[:, k + 2]) / (np.hypot(*r[:, k].T) * np.hypot(*r[:, k + 2].T))
            ts = np.degrees(np.arccos(np.clip(np.nan_to_num(cs, nan=1.0), 0.0, 1.0)))
            tv = np.degrees(np.arccos(np.clip(np.nan_to_num(cv, nan=1.0), -1.0, 1.0)))
            par = (tv >= min_deg) & (ts <= frac * tv)
            vert[par, k] = False
            vert[par, k + 2] = False
    w02 = vert[:, 0] & vert[:, 2] & ~vert[:, 1] & ~vert[:, 3]
    w13 = vert[:, 1] & vert[:, 3] & ~vert[:, 0] & ~vert[:, 2]
    return w02 | w13, ~vert.any(axis=1), np.where(w13, 1, 0)


def _facade_top_side(V: np.ndarray, vp: np.ndarray, first_vertical: np.ndarray) -> np.ndarray:
    """Index of a facade's top side: of its two horizontal sides, the one farther from the
    vanishing point (the roof line; the bottom is nearer the nadir)."""
    h1 = first_vertical + 1
    h2 = (h1 + 2) % 4
    mid = 0.5 * (V + np.roll(V, -1, axis=1))
    dist = np.hypot(*(mid - vp).transpose(2, 0, 1))
    r = np.arange(len(V))
    return np.where(dist[r, h1] >= dist[r, h2], h1, h2)


def _roof_corner_lines(L: "_Lines", C: "_CornerSet", vp: np.ndarray, prm: "ShapeParams",
                       dev: np.ndarray | None = None):
    """True for lines that form a corner with a horizontal line (not on a ray to the vanishing
    point) reaching away from the vanishing point: the line could be a roof's edge, with the
    roof beyond it. A window row or a kerb inside a facade or on the ground has no such corner
    as often."""
    out = np.zeros(len(L), bool)
    if len(C.belief) == 0:
        return out
    if dev is None:
        dev = _ray_deviation_deg(L.mid, L.u, vp)
    for x, y, ey in ((C.a, C.b, C.end_b), (C.b, C.a, C.end_a)):
        far = np.where((ey == 0)[:, None], L.p2[y], L.p1[y])
        sf = np.sign(_dot(far - C.vertex, L.n[x]))
        sv = np.sign(_dot(vp - C.vertex, L.n[x]))
        m = (dev[y] > prm.facade_ray_tolerance_deg) & (sf != sv) & (sf != 0)
        out[x[m]] = True
    return out


def _hanging_verticals(V: np.ndarray, vp: np.ndarray, ev: "_Evidence", prm: "ShapeParams"):
    """True for quads with a vertical edge hanging from one of their vertices: along the ray
    from the vertex towards the vanishing point, outside the quad, the first facade_min_lean_px
    are supported by edges over 60 %. A roof's nadir-facing corners are the tops of its
    building's vertical edges; the corners of a piece of ground have none going that way (a
    building standing on it rises away from the nadir)."""
    P = len(V)
    if P == 0:
        return np.zeros(0, bool)
    S = V.reshape(-1, 2)
    r = vp - S
    rn = np.hypot(r[:, 0], r[:, 1])
    r = r / np.maximum(rn, 1e-12)[:, None]
    n = max(int(round(prm.facade_min_lean_px)), 1)
    # Start 1 px out of the vertex so that the quad's own sides do not count.
    A = S + r
    hit, _ = ev.hits(A, A + n * r, np.full(len(S), n, np.int64), 0.0)
    frac = hit.reshape(-1, n).mean(axis=1)
    # The ray must leave the quad there (a corner facing the nadir), and not end at the point.
    centre = np.repeat(V.mean(axis=1), 4, axis=0)
    ok = (frac >= 0.6) & (_dot(r, S - centre) > 0) & (rn > 2 * n)
    return ok.reshape(P, 4).any(axis=1)


@numba.njit(cache=True, nogil=True)
def _row_texture_nb(gx, gy, A0, A1, B0, B1, ncols, nmax, trim, tau, cos_min):
    # pragma: no cover - compiled; checked against _row_texture_py
    # For each quad with top A0 -> A1 and bottom B0 -> B1 (B0 under A0): ncols[i] sample lines
    # from the top to the bottom at fractions (j + 0.5) / ncols[i] of the top, 1 sample per px
    # (at most nmax, evenly spread) with trim px left out at both ends (the top's and bottom's
    # own edges); the fraction of the
    # samples inside the image whose nearest pixel has a gradient across the TOP's direction
    # of at least tau and within acos(cos_min) of its normal. NaN when no sample lies inside.
    h, w = gx.shape
    out = np.full(len(ncols), np.nan)
    c2 = cos_min * cos_min
    for i in range(len(ncols)):
        tx = A1[i, 0] - A0[i, 0]
        ty = A1[i, 1] - A0[i, 1]
        tl = math.sqrt(tx * tx + ty * ty)
        if tl <= 0.0:
            continue
        nx = -ty / tl
        ny = tx / tl
        nh = 0
        ni = 0
        nc = ncols[i]
        for j in range(nc):
            f = (j + 0.5) / nc
            px0 = A0[i, 0] + f * tx
            py0 = A0[i, 1] + f * ty
            dx = B0[i, 0] + f * (B1[i, 0] - B0[i, 0]) - px0
            dy = B0[i, 1] + f * (B1[i, 1] - B0[i, 1]) - py0
            ln = math.sqrt(dx * dx + dy * dy)
            span = ln - 2.0 * trim
            n = min(int(math.floor(span)), nmax)
            for s in range(max(n, 0)):
                t = (trim + (s + 0.5) * span / n) / ln
                qx = int(math.floor(px0 + t * dx + 0.5))
                qy = int(math.floor(py0 + t * dy + 0.5))
                if qx < 0 or qy < 0 or qx >= w or qy >= h:
                    continue
                ni += 1
                g0 = gx[qy, qx]
                g1 = gy[qy, qx]
                c = abs(g0 * nx + g1 * ny)
                if c >= tau and c * c >= c2 * (g0 * g0 + g1 * g1):
                    nh += 1
        if ni > 0:
            out[i] = nh / ni
    return out


def _row_texture_py(gx, gy, A0, A1, B0, B1, ncols, nmax, trim, tau, cos_min):
    """Reference for :func:`_row_texture_nb` (numpy, per quad)."""
    h, w = gx.shape
    out = np.full(len(ncols), np.nan)
    for i in range(len(ncols)):
        t = A1[i] - A0[i]
        tl = float(np.hypot(*t))
        if tl <= 0.0:
            continue
        nrm = np.array([-t[1], t[0]]) / tl
        f = (np.arange(ncols[i]) + 0.5) / ncols[i]
        P = A0[i] + f[:, None] * t
        D = B0[i] + f[:, None] * (B1[i] - B0[i]) - P
        ln = np.hypot(D[:, 0], D[:, 1])
        span = ln - 2 * trim
        n = np.minimum(np.floor(span), nmax).astype(np.int64)
        pts = [P[j] + ((trim + (np.arange(max(n[j], 0)) + 0.5) * span[j] / max(n[j], 1))
                       / ln[j])[:, None] * D[j] for j in range(len(f))]
        q = np.floor(np.concatenate(pts + [np.zeros((0, 2))]) + 0.5).astype(np.int64)
        q = q[(q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w) & (q[:, 1] < h)]
        if len(q) == 0:
            continue
        g0, g1 = gx[q[:, 1], q[:, 0]], gy[q[:, 1], q[:, 0]]
        c = np.abs(g0 * nrm[0] + g1 * nrm[1])
        out[i] = np.mean((c >= tau) & (c * c >= cos_min ** 2 * (g0 * g0 + g1 * g1)))
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _bilinear(V, i, fa, fb):  # pragma: no cover - compiled
    # The point at fractions (fa, fb) of quad i, bilinear in its vertices 0..3.
    px = ((1 - fa) * (1 - fb) * V[i, 0, 0] + fa * (1 - fb) * V[i, 1, 0]
          + fa * fb * V[i, 2, 0] + (1 - fa) * fb * V[i, 3, 0])
    py = ((1 - fa) * (1 - fb) * V[i, 0, 1] + fa * (1 - fb) * V[i, 1, 1]
          + fa * fb * V[i, 2, 1] + (1 - fa) * fb * V[i, 3, 1])
    return px, py


@numba.njit(cache=True, nogil=True)
def _clutter_nb(gx, gy, V, n, margin, tau):
    # pragma: no cover - compiled; checked against _clutter_py
    # Fraction of an n[i] x n[i] lattice in quad i (bilinear in its vertices 0..3, fractions
    # margin + (1 - 2 margin) (k + 0.5) / n) whose nearest pixel has a gradient >= tau; NaN
    # when no sample lies in the image.
    h, w = gx.shape
    out = np.full(len(n), np.nan)
    t2 = tau * tau
    for i in range(len(n)):
        nh = 0
        ni = 0
        for a in range(n[i]):
            fa = margin + (1.0 - 2.0 * margin) * (a + 0.5) / n[i]
            # Requests the next lattice row (of this quad or the next one) a row ahead: its
            # samples lie px apart, a cache miss each (a hint: dense 4096^2 tile 31 -> 26 ms).
            an = i if a + 1 < n[i] else i + 1
            if an < len(n):
                ga = margin + (1.0 - 2.0 * margin) * ((a + 1 if an == i else 0) + 0.5) / n[an]
                for b in range(n[an]):
                    gb = margin + (1.0 - 2.0 * margin) * (b + 0.5) / n[an]
                    px, py = _bilinear(V, an, ga, gb)
                    qx = min(max(int(px + 0.5), 0), w - 1)
                    qy = min(max(int(py + 0.5), 0), h - 1)
                    _prefetch(gx, qy, qx)
                    _prefetch(gy, qy, qx)
            for b in range(n[i]):
                px, py = _bilinear(V, i, fa, margin + (1.0 - 2.0 * margin) * (b + 0.5) / n[i])
                qx = int(math.floor(px + 0.5))
                qy = int(math.floor(py + 0.5))
                if qx < 0 or qy < 0 or qx >= w or qy >= h:
                    continue
                ni += 1
                if gx[qy, qx] * gx[qy, qx] + gy[qy, qx] * gy[qy, qx] >= t2:
                    nh += 1
        if ni > 0:
            out[i] = nh / ni
    return out


def _clutter_py(gx, gy, V, n, margin, tau):
    """Reference for :func:`_clutter_nb` (numpy, per quad)."""
    h, w = gx.shape
    out = np.full(len(n), np.nan)
    for i in range(len(n)):
        f = margin + (1.0 - 2.0 * margin) * (np.arange(n[i]) + 0.5) / n[i]
        fa, fb = (x.ravel()[:, None] for x in np.meshgrid(f, f, indexing="ij"))
        p = ((1 - fa) * (1 - fb) * V[i, 0] + fa * (1 - fb) * V[i, 1] + fa * fb * V[i, 2]
             + (1 - fa) * fb * V[i, 3])
        q = np.floor(p + 0.5).astype(np.int64)
        q = q[(q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w) & (q[:, 1] < h)]
        if len(q):
            out[i] = np.mean(np.hypot(gx[q[:, 1], q[:, 0]], gy[q[:, 1], q[:, 0]]) >= tau)
    return out


def _clutter(V: np.ndarray, prm: "ShapeParams", ev: "_Evidence", spacing: float = 4.0,
             n_min: int = 4, n_max: int = _CLUTTER_N) -> np.ndarray:
    """Fraction of a quad's interior with a gradient of at least ``roof_clutter_gradient``
    (``roof_clutter_max``): low on a roof, high on a parking lot or a street block. Sampled
    on an n x n lattice, n about sqrt(area) / ``spacing`` within ``n_min`` .. ``n_max``."""
    V = np.ascontiguousarray(V, np.float64).reshape(-1, 4, 2)
    side = np.sqrt(np.abs(_shoelace(V)))
    n = np.clip(np.round(side / spacing), n_min, n_max).astype(np.int64)
    return _clutter_nb(ev.gx, ev.gy, V, n, 0.05, float(prm.roof_clutter_gradient))


def _row_texture(V: np.ndarray, top: np.ndarray, ev: "_Evidence", prm: "ShapeParams"):
    """Fraction of a facade's interior on edges parallel to its top (``facade_texture_*``):
    a wall's window rows and floor lines run parallel to the roof edge, whereas a strip of
    ground that the facade hypothesis mistook for a wall (between kerbs, lane lines or car
    rows running along the rays) is textured along its 'vertical' sides. V (F, 4, 2), ``top``
    (F,) the index of the top side; the bottom is the opposite side."""
    r = np.arange(len(V))
    A0, A1 = V[r, top], V[r, (top + 1) % 4]
    B0, B1 = V[r, (top + 3) % 4], V[r, (top + 2) % 4]
    tl = np.hypot(*(A1 - A0).T)
    ncols = np.clip(np.round(tl / prm.facade_texture_column_px), 2, 16).astype(np.int64)
    # A fraction: a few hundred samples estimate it well (bounded work on tall facades).
    nmax = max(prm.facade_texture_samples // 16, 4)
    c = lambda x: np.ascontiguousarray(x, np.float64)  # noqa: E731
    return _row_texture_nb(ev.gx, ev.gy, c(A0), c(A1), c(B0), c(B1), ncols, nmax, 3.0,
                           float(ev.tau),
                           math.cos(math.radians(prm.facade_texture_angle_deg)))


def _beyond_top_clutter(V: np.ndarray, top: np.ndarray, vp: np.ndarray, ev: "_Evidence",
                        prm: "ShapeParams") -> np.ndarray:
    """Clutter (as :func:`_clutter`) of the band beyond each facade's top, from
    ``facade_roof_near_px`` to ``facade_roof_far_px`` along the top's normal away from the
    vanishing point: where a wall hangs from a roof edge the roof lies there (one surface,
    smooth but for a few fixtures); a facade hypothesis hung from a kerb, a lane line or a car
    row has ground there. V (F, 4, 2), ``top`` (F,) the top side's index; NaN where the band
    lies outside the image."""
    if len(V) == 0:
        return np.zeros(0)
    r = np.arange(len(V))
    A0, A1 = V[r, top], V[r, (top + 1) % 4]
    t = A1 - A0
    n = np.column_stack([-t[:, 1], t[:, 0]]) / np.maximum(np.hypot(*t.T), 1e-12)[:, None]
    n *= np.where(_dot(0.5 * (A0 + A1) - vp, n) < 0, -1.0, 1.0)[:, None]
    d0, d1 = prm.facade_roof_near_px, max(prm.facade_roof_far_px, prm.facade_roof_near_px + 1)
    Q = np.stack([A0 + d0 * n, A1 + d0 * n, A1 + d1 * n, A0 + d1 * n], axis=1)
    return _clutter(Q, prm, ev, spacing=8.0, n_min=2, n_max=int(prm.facade_roof_lattice))


def _sides_facing(V: np.ndarray, vp: np.ndarray) -> np.ndarray:
    """(P, 4) whether side k of each quad (vertex k -> k+1) faces the vanishing point: its
    outward normal points to the vanishing point's side (a wall shows under it)."""
    B = np.roll(V, -1, axis=1)
    mid = 0.5 * (V + B)
    d = B - V
    nrm = np.stack([-d[..., 1], d[..., 0]], axis=-1)
    out_n = np.sign(np.sum((mid - V.mean(axis=1)[:, None]) * nrm, axis=-1))
    return out_n * np.sum((vp - mid) * nrm, axis=-1) > 0


def _border_facing(V: np.ndarray, vp: np.ndarray, on_border: np.ndarray) -> np.ndarray:
    """True for quads with a side on the tile border (``on_border``, (P, 4)) that faces the
    vanishing point: the side a roof's facade would hang from lies on the border, the facade
    beyond it."""
    if len(V) == 0:
        return np.zeros(0, bool)
    return (on_border & _sides_facing(V, vp)).any(axis=1)


def _attached(V: np.ndarray, vp: np.ndarray, facade: np.ndarray, first_vertical: np.ndarray,
              horizontal: np.ndarray, prm: "ShapeParams") -> tuple[np.ndarray, np.ndarray]:
    """Roof-facade pairs. True for horizontal quads with a facade hanging from one of their
    sides: the facade's top side (its horizontal side farther from the vanishing point) lies
    along the side, and the facade lies on the vanishing point's side of it, the quad on the
    other (a roof; a piece of ground meets facades at their bottom, on the far side); and True
    for the facades hanging from such a quad."""
    P = len(V)
    out = np.zeros(P, bool)
    out_f = np.zeros(P, bool)
    W = np.flatnonzero(facade)
    R = np.flatnonzero(horizontal)
    if len(W) == 0 or len(R) == 0:
        return out, out_f
    top = _facade_top_side(V[W], vp, first_vertical[W])
    TA, TB = V[W, top], V[W, (top + 1) % 4]
    tol = prm.attach_distance_px
    lo = np.minimum(TA, TB) - tol
    hi = np.maximum(TA, TB) + tol
    boxes = np.concatenate([V[R], np.stack([lo, np.c_[hi[:, 0], lo[:, 1]], hi,
                                            np.c_[lo[:, 0], hi[:, 1]]], axis=1)])
    i, j = _bbox_pairs(boxes)
    nR = len(R)
    m1 = (i < nR) & (j >= nR)
    m2 = (j < nR) & (i >= nR)
    r = np.r_[i[m1], j[m2]]
    w = np.r_[j[m1], i[m2]] - nR
    if len(r) == 0:
        return out, out_f
    td = TB[w] - TA[w]
    tl = np.hypot(td[:, 0], td[:, 1])
    tu = td / np.maximum(tl, 1e-12)[:, None]
    cw = V[W[w]].mean(axis=1)
    cr = V[R[r]].mean(axis=1)
    sin_max = math.sin(math.radians(prm.attach_max_angle_deg))
    for k in range(4):
        a, b = V[R[r], k], V[R[r], (k + 1) % 4]
        d = b - a
        ln = np.hypot(d[:, 0], d[:, 1])
        u = d / np.maximum(ln, 1e-12)[:, None]
        n = np.column_stack([-u[:, 1], u[:, 0]])
        ok = np.abs(_cross(u, tu)) <= sin_max
        ok &= (np.abs(_dot(TA[w] - a, n)) <= tol) & (np.abs(_dot(TB[w] - a, n)) <= tol)
        t1, t2 = _dot(TA[w] - a, u), _dot(TB[w] - a, u)
        ov = np.minimum(np.maximum(t1, t2), ln) - np.maximum(np.minimum(t1, t2), 0.0)
        ok &= ov >= prm.attach_min_overlap * np.minimum(ln, tl)
        side_w = np.sign(_dot(cw - a, n))
        ok &= (side_w != np.sign(_dot(cr - a, n))) & (side_w == np.sign(_dot(vp - a, n)))
        out[R[r[ok]]] = True
        out_f[W[w[ok]]] = True
    return out, out_f


# --------------------------------------------------------------------------------------------
# Conflict rules on parallelograms
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _bbox_pairs_nb(order, lo, hi):  # pragma: no cover - compiled; checked against _bbox_pairs_py
    # Sweep along x in `order` (boxes by lo x): pairs (order[a], order[b]), a < b, whose x- and
    # y-extents overlap, in the order of a then b (as _bbox_pairs_py lists them).
    n = len(order)
    cap = 4 * n + 16
    oi = np.empty(cap, np.int64)
    oj = np.empty(cap, np.int64)
    m = 0
    for a in range(n):
        i = order[a]
        for b in range(a + 1, n):
            j = order[b]
            if lo[j, 0] > hi[i, 0]:
                break
            if lo[i, 1] <= hi[j, 1] and lo[j, 1] <= hi[i, 1]:
                if m == cap:
                    cap *= 2
                    t1 = np.empty(cap, np.int64)
                    t2 = np.empty(cap, np.int64)
                    t1[:m] = oi[:m]
                    t2[:m] = oj[:m]
                    oi = t1
                    oj = t2
                oi[m] = i
                oj[m] = j
                m += 1
    return oi[:m], oj[:m]


def _bbox_pairs(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of polygons whose bounding boxes overlap (sweep along x, a compiled kernel)."""
    lo = np.ascontiguousarray(V.min(axis=1))
    hi = np.ascontiguousarray(V.max(axis=1))
    order = np.argsort(lo[:, 0], kind="stable")
    return _bbox_pairs_nb(order.astype(np.int64), lo, hi)


def _bbox_pairs_py(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference for :func:`_bbox_pairs` (numpy)."""
    lo = V.min(axis=1)
    hi = V.max(axis=1)
    order = np.argsort(lo[:, 0], kind="stable")
    xs = lo[order, 0]
    end = np.searchsorted(xs, hi[order, 0], "right")
    cnt = np.maximum(end - np.arange(len(order)) - 1, 0)
    i, j = _expand_ranges(np.arange(len(order)) + 1, cnt)
    i, j = order[i], order[j]
    ok = (lo[i, 1] <= hi[j, 1]) & (lo[j, 1] <= hi[i, 1])
    return i[ok], j[ok]


def _bbox_pair_count(V: np.ndarray) -> int:
    """Number of pairs :func:`_bbox_pairs` would examine (x-overlaps), without listing them."""
    if len(V) < 2:
        return 0
    lo = np.sort(V[:, :, 0].min(axis=1))
    hi = V[:, :, 0].max(axis=1)[np.argsort(V[:, :, 0].min(axis=1), kind="stable")]
    end = np.searchsorted(lo, hi, "right")
    return int(np.maximum(end - np.arange(len(lo)) - 1, 0).sum())


def _within_pair_budget(V: np.ndarray, bel: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """Guard for pathological clutter: keep the most believed candidates whose overlap pairs fit
    in ``_MAX_CONFLICT_PAIRS`` (real tiles never come near it)."""
    idx = np.flatnonzero(alive)
    if _bbox_pair_count(V[idx]) <= _MAX_CONFLICT_PAIRS:
        return alive
    idx = idx[np.argsort(-bel[idx], kind="stable")]
    lo, hi = 1, len(idx)  # the pair count grows with the number kept: bisect
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if _bbox_pair_count(V[idx[:mid]]) <= _MAX_CONFLICT_PAIRS:
            lo = mid
        else:
            hi = mid - 1
    out = np.zeros_like(alive)
    out[idx[:lo]] = True
    return out


def _outer_contour(V, area, bel, lines, complemented, prm: ShapeParams,
                   facade: np.ndarray | None = None, ranked: bool = True) -> np.ndarray:
    """Outer contour rule: True for parallelograms inside a larger one they share a line with.

    With ``facade`` flags and ``facade_outer_margin`` >= 0, a facade inside a larger facade
    (both hang from the line they share: the top, so it is another lean of the same top, not
    an outer contour) stays when believed more than it by that margin: the higher-belief rule
    then judges the pair. On train (seeds 1-12) this kept 1 more true wall (a 7 px thick one,
    believed 0.88, inside a 0.56 one reaching into the ground), the same precision. With
    ``ranked`` (the beliefs are the learned ranking's probabilities) and
    ``outer_belief_margin`` >= 0 any inner one believed more than the larger by that margin
    stays."""
    P = len(area)
    inner = np.zeros(P, bool)
    real = lines >= 0
    owner = np.repeat(np.arange(P), real.sum(axis=1))
    i, j = _pairs_within_groups(lines[real])
    if len(i) == 0:
        return inner
    i, j = owner[i], owner[j]
    ok = i != j
    key = _unique_int(np.minimum(i[ok], j[ok]) * P + np.maximum(i[ok], j[ok]))
    i, j = key // P, key % P
    # The smaller one (on equal area the lower belief) is the candidate inner.
    small_i = (area[i] < area[j]) | ((area[i] == area[j]) & (bel[i] < bel[j]))
    s = np.where(small_i, i, j)
    big = np.where(small_i, j, i)
    # A complemented outer one (its fourth side a guess) does not delete a closed inner one.
    ok = ~complemented[big] | complemented[s]
    if facade is not None and prm.facade_outer_margin >= 0:
        ok &= ~(facade[s] & facade[big] & (bel[s] > bel[big] + prm.facade_outer_margin))
    if ranked and prm.outer_belief_margin >= 0:
        # With the learned ranking the beliefs are probabilities: a well-believed roof inside
        # a doubtful street block that shares its edge is no outer contour's inner part.
        ok &= ~(bel[s] > bel[big] + prm.outer_belief_margin)
    s, big = s[ok], big[ok]
    inter = quad_intersection_areas(V[s], V[big])
    inner[s[inter >= prm.contain_min_fraction * area[s]]] = True
    return inner


def _higher_belief(V, area, bel, complemented, alive, prm: ShapeParams) -> np.ndarray:
    """Higher belief rule: greedy by belief over the conflict graph (IoU > overlap_iou_max)."""
    P = len(area)
    idx = np.flatnonzero(alive)
    i, j = _bbox_pairs(V[idx])
    i, j = idx[i], idx[j]
    inter = quad_intersection_areas(V[i], V[j])
    iou = inter / np.maximum(area[i] + area[j] - inter, 1e-12)
    conflict = iou > prm.overlap_iou_max
    indptr, indices = _csr(i[conflict], j[conflict], P)
    order = np.lexsort((np.arange(P), -area, complemented, -bel)).astype(np.int64)
    return _greedy_keep_nb(order, indptr, indices, np.asarray(alive, bool).copy())


def _orient(V: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed area, a flag for clockwise order needed reversing, and convexity of quads."""
    area = _shoelace(V)
    e = np.roll(V, -1, axis=1) - V
    turn = _cross(e, np.roll(e, -1, axis=1)) * np.sign(area)[:, None]
    convex = (turn > 1e-9 * np.maximum(np.abs(area), 1.0)[:, None]).all(axis=1)
    return area, area < 0, convex


# --------------------------------------------------------------------------------------------
# The whole grouping
# --------------------------------------------------------------------------------------------


def _empty_shapes() -> Shapes:
    return Shapes(
        Corners(np.zeros((0, 2)), np.zeros((0, 2), np.int32), np.zeros(0, np.float32)),
        Parallelograms(np.zeros((0, 4, 2)), np.zeros(0, np.float32), np.zeros(0, bool),
                       np.zeros(0, bool), []),
    )


RANKER_FEATURES = (
    "bel", "pre", "alive", "src_closed", "src_comp", "src_facade", "facade", "horizontal",
    "log_area", "min_side", "max_side", "thick", "aspect", "n_lines",
    "s0", "s1", "s2", "s3", "s_top", "s_bot", "s_vmin", "s_vmax",
    "clutter", "beyond", "rows", "n_border", "r_vp", "lean")
"""Columns of :func:`candidate_features` (the ranker's input), in order."""
_RANKER_STEP_PX = 3.0  # side support sampled every 3 px for the ranker (1 px: +50 ms per 16 Mpx)


def candidate_features(V, bel, pre, alive, source, facade, area, lines4, vp, ev: _Evidence,
                       prm: ShapeParams, memo: dict | None = None) -> np.ndarray:
    """The evidence of every candidate parallelogram, as the ranker's input (beyond the paper).

    Parameters
    ----------
    V : (P, 4, 2) vertices; bel, pre : (P,) the rule belief and the belief before the semantic
        caps; alive : (P,) the rules' verdict; source : (P,) SOURCE_*; facade : (P,) facade
        class; area : (P,) px^2; lines4 : (P, 4) line per side (-1: synthetic); vp : (2,) the
        vertical vanishing point; ev, prm : the evidence and the parameters; memo : what
        :func:`_evidence_beliefs` computed for rows of ``V`` already (its ``memo``): those
        values are taken, not sampled again (each is a function of its row alone).

    Returns
    -------
    (P, len(RANKER_FEATURES)) float64, NaN-free (-1 where a feature does not apply): the rule
    beliefs and verdict, the source, the class (facade / horizontal), size and shape (log area,
    shortest / longest side, thickness = area / longest side, aspect), how many sides are
    lines, the edge support of the four sides (sorted; and for the facade reading: top,
    bottom, weaker and stronger vertical), the interior clutter, the clutter of the band
    beyond the top and the row texture (facades only), sides on the tile border, distance to
    the vanishing point and the lean ratio (top-to-bottom over top-to-vanishing-point).
    (The candidate's duplicates -- others at IoU > 0.5, their best belief -- raised the AUC
    0.931 -> 0.944 but not the recall at any precision on the validation tiles: left out.
    The model is trained on exactly these values: a change here needs bench/train_ranker.py.)
    """
    n = len(V)
    F = np.full((n, len(RANKER_FEATURES)), np.nan)
    if n == 0:
        return F
    V = np.asarray(V, np.float64)
    sides = np.hypot(*(np.roll(V, -1, axis=1) - V).transpose(2, 0, 1))
    longest = np.maximum(sides.max(axis=1), 1e-9)
    F[:, 0], F[:, 1], F[:, 2] = bel, pre, alive
    F[:, 3] = source == SOURCE_CLOSED
    F[:, 4] = source == SOURCE_COMPLEMENTED
    F[:, 5] = source == SOURCE_FACADE
    F[:, 6] = facade
    F[:, 8] = np.log1p(area)
    F[:, 9] = sides.min(axis=1)
    F[:, 10] = longest
    F[:, 11] = area / longest
    F[:, 12] = longest / np.maximum(F[:, 11], 1e-9)
    F[:, 13] = (lines4 >= 0).sum(axis=1)
    # Edge support sampled every _RANKER_STEP_PX (the model was trained on these values).
    A = np.ascontiguousarray(V.reshape(-1, 2))
    B = np.ascontiguousarray(np.roll(V, -1, axis=1).reshape(-1, 2))
    counts = np.maximum(np.ceil((sides.reshape(-1) - 4.0) / _RANKER_STEP_PX), 1).astype(np.int64)
    s = _segment_support_nb(ev.gx, ev.gy, A, B, counts, 2.0, int(ev.band), float(ev.tau),
                            float(ev.cos_min), -1.0).reshape(n, 4)
    s = np.nan_to_num(s, nan=1.0)
    F[:, 14:18] = np.sort(s, axis=1)
    h, w = ev.shape
    m = prm.evidence_border_px
    on_b = (V[..., 0] <= m) | (V[..., 0] >= w - 1 - m) | (V[..., 1] <= m) | (V[..., 1] >= h - 1 - m)
    F[:, 25] = (on_b & np.roll(on_b, -1, axis=1)).sum(axis=1)
    fac, hor, first = _quad_classes(V, vp, prm.facade_ray_tolerance_deg, _parallel_rule(prm))
    F[:, 7] = hor
    fac |= facade
    top = _facade_top_side(V, vp, first)
    q = np.arange(n)
    F[:, 18] = s[q, top]
    F[:, 19] = s[q, (top + 2) % 4]
    F[:, 20] = np.minimum(s[q, (top + 1) % 4], s[q, (top + 3) % 4])
    F[:, 21] = np.maximum(s[q, (top + 1) % 4], s[q, (top + 3) % 4])
    memo = memo or {}
    F[:, 22] = _reused(np.arange(n), memo.get("clutter"), None,
                       lambda r: _clutter(V[r], prm, ev))
    f = np.flatnonzero(fac)
    if len(f):
        F[f, 23] = _reused(f, memo.get("beyond"), top,
                           lambda r: _beyond_top_clutter(V[r], top[r], vp, ev, prm))
        F[f, 24] = _reused(f, memo.get("texture"), top,
                           lambda r: _row_texture(V[r], top[r], ev, prm))
    F[:, 26] = np.hypot(*(V.mean(axis=1) - vp).T)
    tm = (V[q, top] + V[q, (top + 1) % 4]) / 2
    bm = (V[q, (top + 2) % 4] + V[q, (top + 3) % 4]) / 2
    F[:, 27] = np.hypot(*(tm - bm).T) / np.maximum(np.hypot(*(tm - vp).T), 1e-9)
    return np.nan_to_num(F, nan=-1.0)


def _reused(want: np.ndarray, known, top, compute) -> np.ndarray:
    """A per-row evidence function at the rows ``want`` (ascending): ``known`` = (rows,
    [tops,] values) computed before, taken where the row's top side (``top``) is the same;
    ``compute(rows)`` for the others."""
    out = np.full(len(want), np.nan)
    todo = np.ones(len(want), bool)
    if known is not None:
        rows, vals = known[0], known[-1]
        if top is not None:
            same = top[rows] == known[1]
            rows, vals = rows[same], vals[same]
        pos = np.searchsorted(want, rows)
        hit = (pos < len(want)) & (want[np.minimum(pos, len(want) - 1)] == rows)
        out[pos[hit]] = vals[hit]
        todo[pos[hit]] = False
    r = np.flatnonzero(todo)
    if len(r):
        out[r] = compute(want[r])
    return out


def _ranker():
    from .ranker import default_ensemble

    model = default_ensemble()
    if model.features != RANKER_FEATURES:
        raise RuntimeError("the shipped ranker was trained on other features; retrain it with "
                           "bench/train_ranker.py")
    return model


def organise(
    lines: Any,
    params: ShapeParams = ShapeParams(),
    image_shape: tuple[int, int] | None = None,
    *,
    edges: Any = None,
    vanishing_point: Any = None,
) -> Shapes:
    """Group line segments into corners and parallelograms (paper II.C).

    Parameters
    ----------
    lines : object with ``p1``, ``p2`` attributes
        (N, 2) end points in the image frame (x = column, y = row), e.g.
        :class:`pipeline.lines.LineSegments`. Other attributes are ignored. Line ids in the
        result are indices into these arrays.
    params : ShapeParams
        Thresholds (see :class:`ShapeParams`).
    image_shape : (H, W), optional
        When given, corners and parallelograms with a vertex farther than ``corner_gap_px``
        outside the image are dropped. Defaults to the shape of ``edges``.
    edges : object with ``gx``, ``gy`` (H, W) gradient images, optional
        E.g. the :class:`pipeline.edges.EdgeMap` the lines came from. Enables the evidence
        stage (module docstring): edge support of every side, facades hanging from lines, and
        the facade / roof semantics. Without it the result is the paper's grouping alone.
    vanishing_point : (x, y), optional
        Vanishing point of vertical edges in the image frame (the nadir ``(u0, v0)`` of the
        camera, when known); else ``params.vanishing_point_x, _y`` if given. Without either,
        and with ``vp_estimate``, it is estimated from the lines
        (:func:`vertical_vanishing_point`). Used only with ``edges``.

    Returns
    -------
    Shapes
        Accepted corners and parallelograms (see :class:`Corners`, :class:`Parallelograms`).

    Raises
    ------
    InputError
        If ``lines`` has no ``p1``/``p2`` or they are not finite (N, 2) arrays of equal shape,
        or ``edges`` / ``vanishing_point`` / ``image_shape`` are malformed or disagree.
    """
    if not isinstance(params, ShapeParams):
        raise TypeError(f"params must be a ShapeParams, got {type(params).__name__}")
    L = _prepare(lines)
    if image_shape is not None:
        try:
            hw = tuple(int(v) for v in tuple(image_shape)[:2])
        except (TypeError, ValueError) as exc:
            raise InputError(f"image_shape must be (H, W), got {image_shape!r}") from exc
        if len(hw) != 2 or min(hw) <= 0:
            raise InputError(f"image_shape must be (H, W) with H, W > 0, got {image_shape!r}")
        image_shape = hw
    ev = None
    if edges is not None:
        ev = _make_evidence(edges, params)
        if image_shape is None:
            image_shape = ev.shape
        elif tuple(image_shape) != tuple(ev.shape):
            raise InputError(f"edges have shape {ev.shape}, image_shape is {image_shape}")
    vp = None
    if vanishing_point is None:
        vanishing_point = params.vanishing_point  # the request's, if given
    if vanishing_point is not None:
        try:
            vp = np.asarray(vanishing_point, dtype=np.float64).reshape(2)
        except (TypeError, ValueError) as exc:
            raise InputError(f"vanishing_point must be (x, y), got {vanishing_point!r}") from exc
        if not np.isfinite(vp).all():
            raise InputError("vanishing_point must be finite")
    if len(L) < 2:
        return _empty_shapes()

    def inside(pts: np.ndarray, m: float = params.corner_gap_px) -> np.ndarray:
        if image_shape is None:
            return np.ones(pts.shape[:-1], bool)
        h, w = image_shape[:2]
        return (pts[..., 0] >= -m) & (pts[..., 0] <= w - 1 + m) & \
               (pts[..., 1] >= -m) & (pts[..., 1] <= h - 1 + m)

    # Corner candidates. A corner's belief exceeds corner_belief_min only if each line's gap is
    # below reach = (1 - corner_belief_min) * corner_gap_px, so end points are within 2 reach.
    reach = (1.0 - params.corner_belief_min) * params.corner_gap_px
    gate = reach if params.corner_t_belief <= params.corner_belief_min else np.inf
    a, b = _endpoint_line_pairs(L, 2.0 * reach, params.corner_neighbours,
                                math.sin(math.radians(params.corner_min_angle_deg)), gate)
    if params.corner_t_belief > params.corner_belief_min:
        ta, tb = _t_junction_pairs(L, reach)
        key = _unique_int(np.r_[a * len(L) + b, ta * len(L) + tb])
        a, b = key // len(L), key % len(L)
    C = _corners(L, a, b, params)
    if ev is not None and params.corner_gap_corners:
        G = _gap_corners(L, ev, params)
        C = _CornerSet(*(np.concatenate([getattr(C, f), getattr(G, f)])
                         for f in C.__dataclass_fields__))
    # Twin lines (a parapet's two edges) count as one side for block-off, U-shapes, closure.
    groups = _end_groups(C)
    twins = _twin_sides(L, C, params, groups)
    C = C.take(~_block_off(L, C, params, twins, groups) & inside(C.vertex))

    # U-shapes, closed parallelograms, complemented ones.
    floor = min(params.parallelogram_belief_min, params.complement_belief_min)
    tw = None if twins is None else _twin_frames(L, twins)
    U = _u_shapes(L, C, params, floor, tw)
    Vc, bc, lc, used = _close(L, C, U, params, tw)
    Uu = U.take(~used)
    if ev is not None and params.corner_gap_evidence:
        # Gaps bridged by edge evidence, for the U-shapes that could still be complemented.
        C, Uu = _gap_evidence(L, C, Uu, ev, params)
    Vs, bs, ls, Us = _complement(L, C, Uu, params, twins is not None)
    Vs, bs, absorber = _absorb(L, Vs, bs, ls, Us, params)

    V = np.concatenate([Vc, Vs]).reshape(-1, 4, 2)
    bel = np.concatenate([bc, bs]).astype(np.float32)
    lines4 = np.concatenate([lc.reshape(-1, 4),
                             np.column_stack([ls.reshape(-1, 3), absorber])]).astype(np.int64)
    comp = np.r_[np.zeros(len(bc), bool), np.ones(len(bs), bool)]
    source = np.r_[np.full(len(bc), SOURCE_CLOSED, np.int8),
                   np.full(len(bs), SOURCE_COMPLEMENTED, np.int8)]
    if ev is not None and params.lcomp:
        # Roofs from one strong corner whose arms follow the edges (two synthetic sides).
        Vl, bl, ll = _corner_completions(L, C, ev, params, lines4)
        V = np.concatenate([V, Vl])
        bel = np.concatenate([bel, bl])
        lines4 = np.concatenate([lines4, ll])
        comp = np.r_[comp, np.ones(len(bl), bool)]
        source = np.r_[source, np.full(len(bl), SOURCE_COMPLEMENTED, np.int8)]

    # Evidence stage: facades hanging from lines when the vertical vanishing point is known.
    if ev is not None and vp is None and params.vp_estimate:
        vp, _ = _vanishing_point(L, image_shape, params)
        if vp is None and params.vp_verify_candidates > 0 and params.ranker:
            verified = _verified_vanishing_point(lines, L, image_shape, edges, params)
            if verified is not None:
                return verified
    rc = None
    if ev is not None and vp is not None:
        dev = _ray_deviation_deg(L.mid, L.u, vp)  # per line, used twice below
        rc = _roof_corner_lines(L, C, vp, params, dev)
    tops = None
    if ev is not None and vp is not None and params.facades:
        # Tops: lines forming a roof corner, or sides of the paper's parallelograms (roofs).
        top_ok = rc.copy()
        side = _unique_int(lines4[lines4 >= 0])
        if twins is not None:
            # One top per twin group (the parapet's other edge would hang the same facade
            # 1-4 px off): none more where the group already has one, else its longest side.
            g = twins[side]
            has = np.zeros(len(L), bool)
            has[twins[rc]] = True
            side = side[~has[g]]
            o = np.lexsort((-L.length[side], twins[side]))
            side = side[o][np.r_[True, np.diff(twins[side][o]) != 0]] if len(side) else side
        top_ok[side] = True
        if params.facade_roof_tops and params.facade_roof_smooth_max > 0:
            # Roof edges whose roof was not found (no corner, no parallelogram): a smooth band
            # beyond the line qualifies it as a top, and believes its facade (the semantics).
            cand = np.flatnonzero(~top_ok & L.valid
                                  & (L.length >= max(params.facade_min_top_px,
                                                     params.facade_roof_top_min_px))
                                  & (dev >= params.facade_horizontal_min_deg))
            Vl = np.stack([L.p1[cand], L.p2[cand], L.p2[cand], L.p1[cand]], axis=1)
            bl = _beyond_top_clutter(Vl, np.zeros(len(cand), np.int64), vp, ev, params)
            top_ok[cand[bl <= params.facade_roof_smooth_max]] = True
        runs = {}
        Vf, bf, lf, tops = _facades(L, vp, ev, params, top_ok, dev, runs)
        if params.vline_facades:
            # With the other facades, so that the semantic caps, the facade contour rule and
            # the conflicts judge them alike. On tuning (seeds 1-8), making them only for tops
            # with no accepted facade (after the semantics), or only for tops whose ray runs
            # gave no facade, did 0.005-0.01 worse in recall at the same precision: where a
            # vertical line is there, the ray runs' lean is often the wrong one.
            Vv, bv, lv = _vertical_line_facades(L, tops, np.zeros(len(L), bool), vp, dev, ev,
                                                params)
            Vf = np.concatenate([Vf, Vv])
            bf = np.concatenate([bf, bv])
            lf = np.concatenate([lf, lv])
        if params.border_facades:
            # Hung upwards from their bottom line to the border; no line on the top side.
            Vb, bb = _border_facades(L, vp, dev, ev, params)
            Vf = np.concatenate([Vf, Vb])
            bf = np.concatenate([bf, bb])
            lf = np.concatenate([lf, np.full(len(bb), -1, np.int64)])
        V = np.concatenate([V, Vf])
        bel = np.concatenate([bel, bf.astype(np.float32)])
        lines4 = np.concatenate([lines4, np.column_stack([lf, np.full((len(lf), 3), -1)])])
        comp = np.r_[comp, np.ones(len(lf), bool)]
        source = np.r_[source, np.full(len(lf), SOURCE_FACADE, np.int8)]
    absorbed = (source == SOURCE_COMPLEMENTED) & (lines4[:, 3] >= 0)

    # Clockwise order (reversing keeps side k on lines[k] after a shift) and convexity.
    area, rev, convex = _orient(V)
    # v0 v1 v2 v3 with sides l0..l3  ->  v3 v2 v1 v0 with sides l2 l1 l0 l3
    V[rev] = V[rev][:, ::-1]
    lines4[rev] = lines4[rev][:, [2, 1, 0, 3]]
    area = np.abs(area)
    # A face cut by the tile may reach farther out than a corner's gap (its vertex beyond
    # the border is where its sides meet, not where lines end).
    out_m = max(params.corner_gap_px, params.parallelogram_outside_px)
    alive = convex & inside(V, out_m).all(axis=1) & (area > 0)
    if ev is not None:
        # The size rule below where it is already decided (a complemented base does not move):
        # spares the evidence work.
        base = np.hypot(*(V[:, 2] - V[:, 1]).T)
        alive &= ~((source == SOURCE_COMPLEMENTED) & (base < params.complement_min_side_px))
        V = _place_complements(V, bel, lines4, source, alive, ev, params)
        area, _, convex = _orient(V)
        alive &= convex & inside(V, out_m).all(axis=1) & (area > 0)
        area = np.abs(area)
        memo: dict = {}  # evidence the ranker's features reuse
        bel, facade, pre = _evidence_beliefs(V, bel, lines4, source, alive, ev, vp, params, rc,
                                             with_edge=True, memo=memo)
        roof_ok = alive & ~facade & (pre > params.evidence_belief_min)
        alive &= bel > params.evidence_belief_min
        if params.roof_wall_roofs == "accepted":
            roof_ok &= alive
        for stage in ("shared", "roof", "search", "farthest", "extend"):
            if vp is None or not params.facades:
                break
            if stage == "shared" and params.shared_lean:
                Vn, bn, ln = _shared_lean_facades(L, tops, V, lines4, source, alive & facade,
                                                  vp, ev, params)
            elif stage == "roof" and params.roof_walls:
                n0 = len(roof_ok)
                Vn, bn, ln, held = _roof_walls(V[:n0], roof_ok, lines4[:n0], V, alive & facade,
                                               lines4, source, vp, ev, params)
                # A roof carrying a believed wall is attached: its semantic cap goes.
                bel[:n0][held] = np.maximum(bel[:n0][held], pre[held])
                alive[:n0] |= held & (pre > params.evidence_belief_min)
            elif stage == "search" and params.facade_lean_search:
                Vn, bn, ln = _searched_facades(tops, runs, V, lines4, source, alive & facade,
                                               vp, ev, params)
            elif stage == "farthest" and params.farthest_facades:
                Vn, bn, ln = _farthest_facades(tops, runs, _free_roof_tops(
                    L, tops, V, lines4, source, alive, facade, vp, params), vp, ev, params)
            elif stage == "extend" and params.facade_extend_px > 0:
                Vn, bn, ln = _extended_facades(V, lines4, source, alive & facade, vp, ev,
                                               params)
            else:
                continue
            an, revn, cvn = _orient(Vn)
            Vn[revn] = Vn[revn][:, ::-1]
            l4n = np.column_stack([ln, np.full((len(ln), 3), -1)]).astype(np.int64)
            l4n[revn] = l4n[revn][:, [2, 1, 0, 3]]
            okn = (cvn & inside(Vn, out_m).all(axis=1) & (np.abs(an) > 0)
                   & (bn > params.evidence_belief_min))
            V = np.concatenate([V, Vn])
            bel = np.concatenate([bel, bn.astype(np.float32)])
            lines4 = np.concatenate([lines4, l4n])
            comp = np.r_[comp, np.ones(len(bn), bool)]
            source = np.r_[source, np.full(len(bn), SOURCE_FACADE, np.int8)]
            absorbed = np.r_[absorbed, np.zeros(len(bn), bool)]
            area = np.r_[area, np.abs(an)]
            alive = np.r_[alive, okn]
            facade = np.r_[facade, np.ones(len(bn), bool)]
        # Small complemented parallelograms are clutter (cars, parking stalls, roof fixtures):
        # on tuning, 21 of the 22 accepted ones with a side under 30 px were false.
        sides = np.hypot(*(np.roll(V, -1, axis=1) - V).transpose(2, 0, 1))
        alive &= ~((source == SOURCE_COMPLEMENTED)
                   & (sides.min(axis=1) < params.complement_min_side_px))
        # Slivers: on tuning, 104 of the 122 accepted facades thinner than 8 px were false
        # (kerbs, crosswalk ends and parking rows leaning along their own top).
        alive &= ~((source == SOURCE_FACADE) & _facade_too_small(area, sides.max(axis=1), params))
        alive &= ~_facade_contour(V, area, bel, facade & alive, params)

        if params.ranker and vp is not None:
            # The learned ranking (beyond the paper, see pipeline.ranker): the rules' beliefs
            # separate true from false candidates poorly (ROC AUC 0.65 on unseen tiles against
            # 0.94), and the conflict rules below keep whichever is believed more.
            X = candidate_features(V, bel, np.r_[pre, bel[len(pre):]], alive, source, facade,
                                   area, lines4, vp, ev, params, memo)
            p = _ranker().predict_proba(X)
            # Complete evidence keeps the rules' verdict: a candidate they accept with all
            # four sides supported (on validation tiles 92 % of those are true) stays at
            # least as believed as they say. The ensemble learnt the simulator's walls (window
            # rows, shadows): on a plain wall with four clean edges it is out of its data.
            full = alive & (X[:, RANKER_FEATURES.index("s0")] >= params.ranker_keep_support)
            bel = np.where(full, np.maximum(p, bel), p).astype(np.float32)
            # Otherwise it decides alone, among the geometrically valid candidates (what the
            # rules killed for a low belief or a size rule, it may revive).
            _, _, cvx = _orient(V)
            alive = cvx & (area > 0) & inside(V, out_m).all(axis=1) & (bel > params.ranker_min)
    # Conflict rules on parallelograms: outer contour, then higher belief.
    alive = _within_pair_budget(V, bel, alive)
    ranked = ev is not None and vp is not None and params.ranker
    alive &= ~_outer_contour(V, area, bel, np.where(alive[:, None], lines4, -1), comp, params,
                             source == SOURCE_FACADE, ranked=ranked)
    keep = _higher_belief(V, area, bel, comp, alive, params) if alive.any() else alive
    k = np.flatnonzero(keep)
    k = k[np.lexsort((k, -bel[k]))]
    V, bel, comp, absorbed, lines4, source = (V[k], bel[k], comp[k], absorbed[k], lines4[k],
                                              source[k])

    # Closed ones start at their top-most vertex, complemented ones keep the synthetic side
    # last, facades start with their top side (the line).
    start = np.argmin(V[:, :, 1] + 1e-6 * V[:, :, 0], axis=1)
    start = np.where(comp, 0, start)
    # A corner completion (two real sides, adjacent) starts with them: sides 2, 3 synthetic.
    pair = (lines4 >= 0) & (np.roll(lines4, -1, axis=1) >= 0)
    start = np.where(_completions(source, lines4), np.argmax(pair, axis=1), start)
    start = np.where(source == SOURCE_FACADE, np.argmax(lines4 >= 0, axis=1), start)
    roll = (np.arange(4)[None, :] + start[:, None]) % 4
    V = np.take_along_axis(V, roll[:, :, None], axis=1)
    lines4 = np.take_along_axis(lines4, roll, axis=1)
    out_lines = [tuple(int(x) for x in row if x >= 0) for row in lines4]

    # One output corner per line pair (T-junction pieces can give two), the more believed.
    pkey = np.minimum(C.a, C.b).astype(np.int64) * len(L) + np.maximum(C.a, C.b)
    o = np.lexsort((-C.belief, pkey))
    o = o[np.r_[True, pkey[o][1:] != pkey[o][:-1]]] if len(o) else o
    pair = np.column_stack([pkey[o] // len(L), pkey[o] % len(L)]).astype(np.int32)
    return Shapes(
        Corners(C.vertex[o].astype(np.float64), pair, C.belief[o].astype(np.float32)),
        Parallelograms(V.astype(np.float64), bel, comp, absorbed, out_lines, source,
                       lines4.astype(np.int64)),
        None if vp is None else np.asarray(vp, np.float64),
    )


def _evidence_beliefs(V, bel, lines4, source, alive, ev: _Evidence, vp, prm: ShapeParams,
                      roof_corner: np.ndarray | None = None, with_edge: bool = False,
                      memo: dict | None = None):
    """Combined belief with image evidence: min of the geometric belief, the edge support of
    the sides (all of them, or only the synthetic ones) and, with a vanishing point, the
    facade / roof semantics. With ``with_edge`` also the belief before the semantic caps
    (geometry and edge support only; for :func:`_roof_walls`). ``memo``: a dict that receives
    the interior clutter, the clutter beyond the top and the row texture computed here, by
    row of ``V`` (:func:`candidate_features` reuses them)."""
    out = bel.astype(np.float64).copy()
    facade_all = np.zeros(len(bel), bool)
    idx = np.flatnonzero(alive)
    if len(idx) == 0:
        if with_edge:
            return out.astype(np.float32), facade_all, out.astype(np.float32)
        return out.astype(np.float32), facade_all
    # Support only of the sides that can lower the belief (a facade's belief is already its
    # evidence; a side's support only matters where the belief could still pass the floor),
    # sampled only until it cannot pass: the result is thresholded at evidence_belief_min.
    floor = prm.evidence_belief_min
    need = np.broadcast_to(((source[idx] != SOURCE_FACADE) & (out[idx] > floor))[:, None],
                           (len(idx), 4)).copy()
    if prm.evidence_sides == "synthetic":
        need &= lines4[idx] < 0
    Vi = V[idx]
    # A side along the image border (a face cut by the tile: the parallelogram closes there)
    # has no edge to show, which is no evidence against it.
    h, w = ev.shape
    m = prm.evidence_border_px
    P0, P1 = Vi, np.roll(Vi, -1, axis=1)
    on_border = ((P0[..., 0] <= m) & (P1[..., 0] <= m)) | ((P0[..., 1] <= m) & (P1[..., 1] <= m))
    on_border |= (P0[..., 0] >= w - 1 - m) & (P1[..., 0] >= w - 1 - m)
    on_border |= (P0[..., 1] >= h - 1 - m) & (P1[..., 1] >= h - 1 - m)
    need &= ~on_border
    s = np.full((len(idx), 4), np.nan)
    r, k = np.nonzero(need)
    s[r, k] = ev.support_above(Vi[r, k], Vi[r, (k + 1) % 4], floor)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: no evidence needed
        edge = np.nan_to_num(np.nanmin(s, axis=1), nan=1.0)
    # A facade's belief is already the evidence of its synthetic sides.
    edge = np.where(source[idx] == SOURCE_FACADE, 1.0, edge)
    out[idx] = np.minimum(out[idx], edge)
    pre = out.astype(np.float32)
    if vp is not None:
        facade, horizontal, first = _quad_classes(Vi, vp, prm.facade_ray_tolerance_deg,
                                                  _parallel_rule(prm))
        top_side = _facade_top_side(Vi, vp, first)  # a facade's roof line (used below)
        facade |= source[idx] == SOURCE_FACADE
        good = out[idx] > prm.evidence_belief_min
        # The interior of the horizontal quads (roof_clutter_*): a cluttered one is ground,
        # whatever hangs from it (a kerb, a car, a tree), and a smooth one may be a roof whose
        # walls were not found.
        smooth_on = prm.smooth_roof_belief > prm.unattached_belief
        ground_on = prm.roof_clutter_ground < 1.0
        clut = np.full(len(idx), np.nan)
        if smooth_on or ground_on:
            hs = np.flatnonzero(horizontal & good)
            clut[hs] = _clutter(Vi[hs], prm, ev)
            if memo is not None:
                memo["clutter"] = (idx[hs], clut[hs])
        cluttered = clut > prm.roof_clutter_ground if ground_on else np.zeros(len(idx), bool)
        att, att_f = _attached(Vi, vp, facade & good, first, horizontal & good & ~cluttered, prm)
        if roof_corner is not None:  # the top side's line forms a roof corner
            top_line = np.take_along_axis(lines4[idx], top_side[:, None], axis=1)[:, 0]
            corner = facade & good & ~att_f & (top_line >= 0) & roof_corner[np.maximum(top_line, 0)]
            rows = np.zeros(len(idx), bool)
            if prm.facade_texture_min > 0:
                # A roof corner alone is weak evidence (kerbs, crosswalks and parking rows make
                # corners everywhere): such a facade must also show rows parallel to its top.
                # On tuning (seeds 1-12), of the accepted facades believed for a corner alone,
                # texture < 0.25 marked 48 of 296 false ones and 5 of 438 correct ones.
                # With textured_facade_belief, the rows alone also lend some belief (a wall
                # whose roof and roof corner were not found).
                alone = prm.textured_facade_belief > prm.unattached_facade_belief
                c = np.flatnonzero((facade & good & ~att_f) if alone else corner)
                tex = _row_texture(Vi[c], top_side[c], ev, prm)
                if memo is not None:
                    memo["texture"] = (idx[c], top_side[c], tex)
                rows[c[tex >= prm.facade_texture_min]] = True
                corner &= rows
                rows[c[tex < prm.textured_facade_min]] = False
            att_f |= corner
        if prm.facade_roof_smooth_max > 0 or prm.facade_roof_ground_min < 1:
            # The roof beyond the top (beyond the paper): a roof edge separates the wall from
            # one smooth surface, a kerb or a lane line separates ground from ground.
            fg = np.flatnonzero(facade & good)
            beyond = np.full(len(idx), np.nan)
            beyond[fg] = _beyond_top_clutter(Vi[fg], top_side[fg], vp, ev, prm)
            if memo is not None:
                memo["beyond"] = (idx[fg], top_side[fg], beyond[fg])
            if prm.facade_roof_smooth_max > 0:
                sm = np.flatnonzero(facade & good & ~att_f
                                    & (beyond <= prm.facade_roof_smooth_max))
                if len(sm):
                    # Both vertical sides (a strip between kerbs running along the rays shows
                    # one strong side; a wall's two sides are its building's corners).
                    ts = top_side[sm]
                    Q, q = Vi[sm], np.arange(len(sm))
                    sv = np.minimum(ev.support(Q[q, (ts + 1) % 4], Q[q, (ts + 2) % 4]),
                                    ev.support(Q[q, (ts + 3) % 4], Q[q, ts]))
                    att_f[sm[np.nan_to_num(sv, nan=1.0) >= prm.facade_roof_vertical_min]] = True
        if prm.border_top_attached:
            # A facade cut by the tile along its top: the roof it hangs from lies beyond the
            # tile, so the lack of one in it is no evidence against the wall.
            att_f |= facade & good & on_border[np.arange(len(idx)), top_side]
        if prm.roof_border_facing:
            # A roof cut by the tile on a nadir-facing side: its facades (hung from those sides,
            # towards the vanishing point) lie outside the tile, so the lack of one is no
            # evidence that it is ground.
            hb = np.flatnonzero(horizontal & good & ~att)
            att[hb] |= _border_facing(Vi[hb], vp, on_border[hb])
        # Hanging verticals only where they can still change the outcome.
        hv = np.flatnonzero(horizontal & good & ~att & ~cluttered)
        att[hv] |= _hanging_verticals(Vi[hv], vp, ev, prm)
        att &= ~cluttered
        cap_h = np.full(len(idx), prm.unattached_belief)
        if smooth_on:
            smooth = ~att & (clut <= prm.roof_clutter_max)
            if not prm.lcomp_smooth:
                # a corner completion (two synthetic sides) is a roof only with a wall
                smooth &= ~_completions(source[idx], lines4[idx])
            cap_h[smooth] = prm.smooth_roof_belief
        cap_f = np.full(len(idx), prm.unattached_facade_belief)
        if roof_corner is not None and prm.facade_texture_min > 0:
            cap_f[rows & ~att_f] = max(prm.textured_facade_belief, prm.unattached_facade_belief)
        sem = np.where(facade, np.where(att_f, 1.0, cap_f),
                       np.where(horizontal, np.where(att, 1.0, cap_h), prm.mixed_belief))
        if prm.facade_roof_ground_min < 1:
            # Ground beyond the top: a kerb's or a lane line's strip, whatever holds it.
            ground_f = facade & (beyond > prm.facade_roof_ground_min)
            sem = np.where(ground_f, np.minimum(sem, prm.facade_roof_ground_belief), sem)
        out[idx] = np.minimum(out[idx], sem)
        facade_all[idx] = facade
    if with_edge:
        return out.astype(np.float32), facade_all, pre
    return out.astype(np.float32), facade_all


def _facade_contour(V, area, bel, facade, prm: ShapeParams) -> np.ndarray:
    """Outer contour rule for facades: True for facades lying (contain_min_fraction of their
    area) inside a larger accepted facade. The paper's rule needs a shared line; a facade
    hanging from a window row shares none with the whole facade (its vertical sides are the
    same rays, not lines), so the test here is geometric."""
    P = len(V)
    inner = np.zeros(P, bool)
    idx = np.flatnonzero(facade & (bel > prm.evidence_belief_min))
    if len(idx) < 2:
        return inner
    i, j = _bbox_pairs(V[idx])
    i, j = idx[i], idx[j]
    small_i = (area[i] < area[j]) | ((area[i] == area[j]) & (bel[i] < bel[j]))
    s = np.where(small_i, i, j)
    big = np.where(small_i, j, i)
    inter = quad_intersection_areas(V[s], V[big])
    ok = inter >= prm.contain_min_fraction * area[s]
    if prm.facade_contour_thin_px > 0:
        # A thin facade inside a larger one from the same roof edge is either the wall hung
        # down to a window row (the larger one right) or the wall itself under a larger
        # hypothesis reaching into the ground (the thin one right). When the thin one is
        # clearly better supported it stays and the higher-belief rule judges the pair: on
        # the train tiles this rule deleted 7 true walls under 20 px thick, which a larger,
        # less believed, false facade contained.
        side_s = np.hypot(*(np.roll(V[s], -1, axis=1) - V[s]).transpose(2, 0, 1)).max(axis=1)
        ok &= ~((area[s] < prm.facade_contour_thin_px * side_s)
                & (bel[s] > bel[big] + prm.facade_contour_thin_margin))
    # A facade mostly inside a clearly larger one believed at least as much is the same wall
    # hung from a window row or a fragment of the roof edge, or a stretch of ground in front
    # of the wall: on tuning (seeds 1-12), of the accepted facades with half their area inside
    # a larger, no less believed facade, 63 were false and 3 correct (against 11 correct and
    # 13 false among the more believed ones, which stay). Of about the same size (thin walls
    # hung with two leans a few px apart) the higher belief rule decides.
    ok |= ((inter >= prm.facade_contain_believed_fraction * area[s]) & (bel[s] <= bel[big])
           & (area[s] < prm.facade_contain_area_ratio * area[big]))
    inner[s[ok]] = True
    return inner
