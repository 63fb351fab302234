//! Closed circuits of straights and constant-curvature arcs, with Frenet coordinates.
//!
//! Every position on or near the road is described by `(s, d)`: `s` is the arc length along the
//! centre line of the carriageway (wrapping at [`Track::length`]) and `d` the signed lateral
//! offset, positive to the left. Lane 0 is the rightmost lane; the merge ramp runs alongside it,
//! one lane width further right, over the [`MergeZone`].
//!
//! Invariant: a `Track` is always closed (the builder checks the end pose against the start pose)
//! and every arc segment turns by at most 90°, which the ray caster's wedge test relies on.

use crate::error::SimError;
use crate::rng::Rng;
use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// Reach of every range sensor (track-edge range finders, car distances, opponent sectors),
/// in metres; a sensor that sees nothing within it reads this value.
pub const SENSOR_RANGE: f64 = 200.0;

/// One straight or arc piece of the centre line.
#[derive(Clone, Debug)]
pub struct Segment {
    /// Arc length at the start of the segment.
    pub s0: f64,
    pub len: f64,
    /// Signed curvature (1/m), positive for a left turn, 0 for a straight.
    pub curvature: f64,
    pub x0: f64,
    pub y0: f64,
    pub heading0: f64,
    /// Lateral offsets of the outer markers (left > 0 > right).
    pub left_edge: f64,
    pub right_edge: f64,
    /// Whether the merge ramp is open alongside lane 0 on this segment.
    pub ramp: bool,
    centre_x: f64,
    centre_y: f64,
    bound_x: f64,
    bound_y: f64,
    bound_r: f64,
}

impl Segment {
    /// Centre-line pose at local arc length `u` and lateral offset `d`.
    #[inline]
    fn pose_local(&self, u: f64, d: f64) -> (f64, f64, f64) {
        let h = self.heading0 + self.curvature * u;
        let (sin_h, cos_h) = h.sin_cos();
        let (cx, cy) = if self.curvature == 0.0 {
            let (s0, c0) = self.heading0.sin_cos();
            (self.x0 + u * c0, self.y0 + u * s0)
        } else {
            let inv = 1.0 / self.curvature;
            (self.centre_x + inv * sin_h, self.centre_y - inv * cos_h)
        };
        (cx - d * sin_h, cy + d * cos_h, h)
    }

    /// Local arc length and lateral offset of a point (u may fall outside `[0, len]`).
    #[inline]
    fn local_coords(&self, x: f64, y: f64) -> (f64, f64) {
        if self.curvature == 0.0 {
            let (sin_h, cos_h) = self.heading0.sin_cos();
            let (dx, dy) = (x - self.x0, y - self.y0);
            (dx * cos_h + dy * sin_h, -dx * sin_h + dy * cos_h)
        } else {
            let (wx, wy) = (x - self.centre_x, y - self.centre_y);
            let (rx, ry) = (self.x0 - self.centre_x, self.y0 - self.centre_y);
            let phi = (rx * wy - ry * wx).atan2(rx * wx + ry * wy);
            let radius = 1.0 / self.curvature.abs();
            let dist = (wx * wx + wy * wy).sqrt();
            if self.curvature > 0.0 {
                (phi * radius, radius - dist)
            } else {
                (-phi * radius, dist - radius)
            }
        }
    }

    /// Distance along a ray to this segment's edge at lateral offset `e`, if it is hit.
    #[inline]
    fn ray_hit_edge(&self, ox: f64, oy: f64, rx: f64, ry: f64, e: f64) -> Option<f64> {
        if self.curvature == 0.0 {
            let (sin_h, cos_h) = self.heading0.sin_cos();
            let (qx, qy) = (self.x0 - e * sin_h, self.y0 + e * cos_h);
            let denom = rx * sin_h - ry * cos_h; // cross(r, t)
            if denom.abs() < 1e-12 {
                return None;
            }
            let (wx, wy) = (qx - ox, qy - oy);
            let t = (wx * sin_h - wy * cos_h) / denom;
            let u = (wx * ry - wy * rx) / denom;
            (t > 0.0 && (0.0..=self.len).contains(&u)).then_some(t)
        } else {
            let radius = 1.0 / self.curvature.abs();
            let rho = if self.curvature > 0.0 {
                radius - e
            } else {
                radius + e
            };
            let (wx, wy) = (ox - self.centre_x, oy - self.centre_y);
            let b = rx * wx + ry * wy;
            let c = wx * wx + wy * wy - rho * rho;
            let disc = b * b - c;
            if disc < 0.0 {
                return None;
            }
            let sq = disc.sqrt();
            let sign = self.curvature.signum();
            let (r0x, r0y) = (self.x0 - self.centre_x, self.y0 - self.centre_y);
            let (ex, ey, _) = self.pose_local(self.len, 0.0);
            let (r1x, r1y) = (ex - self.centre_x, ey - self.centre_y);
            for t in [-b - sq, -b + sq] {
                if t <= 0.0 {
                    continue;
                }
                let (px, py) = (wx + t * rx, wy + t * ry);
                let a1 = (r0x * py - r0y * px) * sign;
                let a2 = (px * r1y - py * r1x) * sign;
                if a1 >= 0.0 && a2 >= 0.0 {
                    return Some(t);
                }
            }
            None
        }
    }
}

/// The stretch of track where the ramp runs alongside lane 0 and its traffic joins it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MergeZone {
    pub start: f64,
    pub end: f64,
}

impl MergeZone {
    pub fn contains(&self, s: f64) -> bool {
        s >= self.start && s < self.end
    }
}

/// What part of the circuit a position is on, for sub-task accounting.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Section {
    Straight = 0,
    Turn = 1,
    Merge = 2,
}

/// Result of projecting a world point onto the track.
#[derive(Clone, Copy, Debug)]
pub struct Projection {
    pub s: f64,
    pub d: f64,
    pub segment: usize,
    pub heading: f64,
}

/// A closed circuit.
#[derive(Clone, Debug)]
pub struct Track {
    pub name: String,
    pub segments: Vec<Segment>,
    pub length: f64,
    pub lanes: usize,
    pub lane_width: f64,
    pub merge: MergeZone,
    /// Curvature from which a curve counts as a "turn" sub-task.
    pub turn_curvature: f64,
    /// Paved shoulder beyond the outer markers (m); grass lies beyond it.
    pub shoulder: f64,
    /// Transverse edge lines closing the ramp at both ends: (x0, y0, x1, y1).
    ramp_ends: [(f64, f64, f64, f64); 2],
}

/// Names accepted by [`Track::named`] (besides `generated:SEED` and `tight:SEED`).
pub const LAYOUT_NAMES: [&str; 3] = ["circuit", "oval", "technical"];

/// Builder that appends pieces and checks the circuit closes.
#[derive(Debug)]
struct TrackBuilder {
    pieces: Vec<(f64, f64)>, // (length, curvature)
}

impl TrackBuilder {
    fn new() -> Self {
        TrackBuilder { pieces: Vec::new() }
    }
    fn straight(&mut self, len: f64) -> &mut Self {
        self.pieces.push((len, 0.0));
        self
    }
    /// `angle_deg` > 0 turns left. Arcs are split into pieces of at most 90°.
    fn arc(&mut self, radius: f64, angle_deg: f64) -> &mut Self {
        let total = angle_deg.to_radians();
        let n = (total.abs() / FRAC_PI_2 - 1e-9).ceil().max(1.0) as usize;
        let piece = total / n as f64;
        for _ in 0..n {
            self.pieces
                .push((radius * piece.abs(), piece.signum() / radius));
        }
        self
    }
}

impl Track {
    /// Whether `name` is a layout [`Track::named`] builds, without building it.
    pub fn check_layout(name: &str) -> Result<(), String> {
        let ok = match seeded_layout(name) {
            Some((_, seed)) => seed.parse::<u64>().is_ok(),
            None => LAYOUT_NAMES.contains(&name),
        };
        if ok {
            Ok(())
        } else {
            Err(format!(
                "unknown track layout {name:?}; known layouts: {}",
                known_layouts()
            ))
        }
    }

    /// One of the built-in layouts, or `FAMILY:SEED` for a seeded family.
    pub fn named(name: &str, lanes: usize, lane_width: f64) -> Result<Track, SimError> {
        if let Some((family, seed)) = seeded_layout(name) {
            let seed: u64 = seed.parse().map_err(|_| SimError::UnknownLayout {
                name: name.to_string(),
                known: known_layouts(),
            })?;
            return match family {
                SeededLayout::Generated => Track::generated(seed, lanes, lane_width),
                SeededLayout::Tight => Track::tight(seed, lanes, lane_width),
            };
        }
        let mut b = TrackBuilder::new();
        let merge = match name {
            // 800 m × 400 m rounded rectangle; the 50 m corner after the merge is the tight turn.
            "circuit" => {
                b.straight(600.0)
                    .arc(50.0, 90.0)
                    .straight(200.0)
                    .arc(150.0, 90.0);
                b.straight(500.0)
                    .arc(150.0, 90.0)
                    .straight(100.0)
                    .arc(150.0, 90.0);
                MergeZone {
                    start: 80.0,
                    end: 330.0,
                }
            }
            "oval" => {
                b.straight(700.0)
                    .arc(100.0, 180.0)
                    .straight(700.0)
                    .arc(100.0, 180.0);
                MergeZone {
                    start: 100.0,
                    end: 350.0,
                }
            }
            "technical" => {
                b.straight(440.0)
                    .arc(40.0, 90.0)
                    .straight(380.0)
                    .arc(80.0, 90.0);
                b.straight(460.0)
                    .arc(60.0, 90.0)
                    .straight(320.0)
                    .arc(120.0, 90.0);
                MergeZone {
                    start: 60.0,
                    end: 310.0,
                }
            }
            _ => {
                return Err(SimError::UnknownLayout {
                    name: name.to_string(),
                    known: known_layouts(),
                });
            }
        };
        Track::from_pieces(name, &b.pieces, merge, lanes, lane_width)
    }

    /// A seeded random circuit: a rounded rectangle with random size and corner radii, and
    /// optionally a pair of S-bends (one on each long side) that keep it closed.
    pub fn generated(seed: u64, lanes: usize, lane_width: f64) -> Result<Track, SimError> {
        let mut rng = Rng::new(seed ^ 0x7472_6163_6b00_0000);
        let r: [f64; 4] = std::array::from_fn(|_| rng.range(40.0, 180.0));
        let width = rng.range(850.0, 1200.0);
        let height = rng.range(380.0, 650.0);
        let bottom = width - r[0] - r[3];
        let top = width - r[1] - r[2];
        let right = height - r[0] - r[1];
        let left = height - r[2] - r[3];
        let mut b = TrackBuilder::new();
        let with_s_bend = rng.uniform() < 0.6;
        let (theta, rs) = (rng.range(10.0, 25.0), rng.range(100.0, 200.0));
        let advance = 2.0 * rs * theta.to_radians().sin();
        let shift = 2.0 * rs * (1.0 - theta.to_radians().cos());
        let merge = MergeZone {
            start: 60.0,
            end: 310.0,
        };
        if with_s_bend {
            // The S-bend sits after the merge zone on the bottom side and mid-way on the top.
            let first = 360.0;
            b.straight(first).arc(rs, -theta).arc(rs, theta);
            b.straight(bottom - first - advance);
        } else {
            b.straight(bottom);
        }
        let extra = if with_s_bend { shift } else { 0.0 };
        b.arc(r[0], 90.0).straight(right + extra).arc(r[1], 90.0);
        if with_s_bend {
            let first = (top - advance) / 2.0;
            b.straight(first).arc(rs, -theta).arc(rs, theta);
            b.straight(top - advance - first);
        } else {
            b.straight(top);
        }
        b.arc(r[2], 90.0).straight(left + extra).arc(r[3], 90.0);
        Track::from_pieces(
            &format!("generated:{seed}"),
            &b.pieces,
            merge,
            lanes,
            lane_width,
        )
    }

    /// A seeded rounded rectangle whose four corners are all tight (radius 35–120 m) and whose
    /// sides vary (the first straight 350–700 m): a training mix of these shows the policy
    /// corners of many radii at many distances from the start, where `circuit` has one tight
    /// corner at one place (`generated:SEED` corners are 40–180 m, after ≥ 600 m).
    pub fn tight(seed: u64, lanes: usize, lane_width: f64) -> Result<Track, SimError> {
        let mut rng = Rng::new(seed ^ 0x7469_6768_7400_0000);
        let r: [f64; 4] = std::array::from_fn(|_| rng.range(35.0, 120.0));
        let bottom = rng.range(350.0, 700.0);
        let right = rng.range(200.0, 450.0);
        // Closing the rectangle: the top and left sides follow from the others (both ≥ 30 m
        // since every radius is ≤ 120 m and the bottom and right sides are ≥ 350 and 200 m).
        let top = bottom + r[0] + r[3] - r[1] - r[2];
        let left = right + r[0] + r[1] - r[2] - r[3];
        let mut b = TrackBuilder::new();
        b.straight(bottom)
            .arc(r[0], 90.0)
            .straight(right)
            .arc(r[1], 90.0)
            .straight(top)
            .arc(r[2], 90.0)
            .straight(left)
            .arc(r[3], 90.0);
        let merge = MergeZone {
            start: 60.0,
            end: 310.0,
        };
        Track::from_pieces(
            &format!("tight:{seed}"),
            &b.pieces,
            merge,
            lanes,
            lane_width,
        )
    }

    fn from_pieces(
        name: &str,
        pieces: &[(f64, f64)],
        merge: MergeZone,
        lanes: usize,
        lane_width: f64,
    ) -> Result<Track, SimError> {
        if lanes == 0 {
            return Err(SimError::BadTrack(
                "a track needs at least one lane (got 0)".into(),
            ));
        }
        if !(lane_width.is_finite() && (2.0..=6.0).contains(&lane_width)) {
            return Err(SimError::BadTrack(format!(
                "lane width must be within 2..=6 m (got {lane_width})"
            )));
        }
        let half = lanes as f64 * lane_width / 2.0;
        // Split pieces at the merge-zone boundaries so each segment has one right edge.
        let mut split: Vec<(f64, f64)> = Vec::with_capacity(pieces.len() + 2);
        let mut s = 0.0;
        for &(len, k) in pieces {
            if len <= 0.0 {
                return Err(SimError::BadTrack(format!(
                    "piece of non-positive length {len}"
                )));
            }
            let mut cuts: Vec<f64> = [merge.start, merge.end]
                .into_iter()
                .filter(|&c| c > s + 1e-9 && c < s + len - 1e-9)
                .collect();
            cuts.sort_by(f64::total_cmp);
            let mut at = s;
            for c in cuts {
                if k != 0.0 {
                    return Err(SimError::BadTrack(
                        "the merge zone must lie on a straight".into(),
                    ));
                }
                split.push((c - at, k));
                at = c;
            }
            split.push((s + len - at, k));
            s += len;
        }
        let mut segments = Vec::with_capacity(split.len());
        let (mut x, mut y, mut h, mut s) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for &(len, k) in &split {
            let mid = s + len / 2.0;
            let ramp = merge.contains(mid);
            let (cx, cy) = if k == 0.0 {
                (0.0, 0.0)
            } else {
                (x - h.sin() / k, y + h.cos() / k)
            };
            let mut seg = Segment {
                s0: s,
                len,
                curvature: k,
                x0: x,
                y0: y,
                heading0: h,
                left_edge: half,
                right_edge: if ramp { -half - lane_width } else { -half },
                ramp,
                centre_x: cx,
                centre_y: cy,
                bound_x: 0.0,
                bound_y: 0.0,
                bound_r: 0.0,
            };
            let (mx, my, _) = seg.pose_local(len / 2.0, 0.0);
            seg.bound_x = mx;
            seg.bound_y = my;
            seg.bound_r = len / 2.0 + half + lane_width + 1.0;
            let (ex, ey, eh) = seg.pose_local(len, 0.0);
            segments.push(seg);
            x = ex;
            y = ey;
            h = eh;
            s += len;
        }
        let heading_err = (h - TAU).abs().min(h.abs());
        if (x * x + y * y).sqrt() > 1e-6 || heading_err > 1e-9 {
            return Err(SimError::BadTrack(format!(
                "layout {name} does not close: ends at ({x:.3}, {y:.3}) heading {:.4} rad",
                h
            )));
        }
        let track = Track {
            name: name.to_string(),
            segments,
            length: s,
            lanes,
            lane_width,
            merge,
            turn_curvature: 1.0 / 120.0,
            shoulder: 2.0,
            ramp_ends: [(0.0, 0.0, 0.0, 0.0); 2],
        };
        let ramp_ends = [merge.start, merge.end].map(|sm| {
            let (x0, y0, _) = track.pose(sm, -half, 0);
            let (x1, y1, _) = track.pose(sm, -half - lane_width, 0);
            (x0, y0, x1, y1)
        });
        Ok(Track { ramp_ends, ..track })
    }

    /// Half the width of the main carriageway (centre line to an outer marker).
    pub fn half_width(&self) -> f64 {
        self.lanes as f64 * self.lane_width / 2.0
    }

    /// Lateral offset of the centre of lane `lane` (0 = rightmost; -1 = the merge ramp).
    pub fn lane_centre(&self, lane: i32) -> f64 {
        -self.half_width() + (lane as f64 + 0.5) * self.lane_width
    }

    /// Lane index of lateral offset `d` (clamped to the carriageway; -1 on the ramp).
    pub fn lane_of(&self, d: f64) -> i32 {
        let i = ((d + self.half_width()) / self.lane_width).floor() as i32;
        i.clamp(-1, self.lanes as i32 - 1)
    }

    /// Wraps `s` into `[0, length)`.
    #[inline]
    pub fn wrap(&self, s: f64) -> f64 {
        let r = s.rem_euclid(self.length);
        if r >= self.length { 0.0 } else { r }
    }

    /// Signed along-track distance from `a` to `b`, in `(-length/2, length/2]`.
    #[inline]
    pub fn delta(&self, a: f64, b: f64) -> f64 {
        let mut d = (b - a).rem_euclid(self.length);
        if d > self.length / 2.0 {
            d -= self.length;
        }
        d
    }

    /// Index of the segment holding `s`, starting the search at `hint`.
    #[inline]
    pub fn segment_at(&self, s: f64, hint: usize) -> usize {
        let s = self.wrap(s);
        let n = self.segments.len();
        let mut i = hint.min(n - 1);
        for _ in 0..3 {
            let seg = &self.segments[i];
            if s < seg.s0 {
                i = if i == 0 { n - 1 } else { i - 1 };
            } else if s >= seg.s0 + seg.len {
                i = if i + 1 == n { 0 } else { i + 1 };
            } else {
                return i;
            }
        }
        self.segments
            .partition_point(|seg| seg.s0 + seg.len <= s)
            .min(n - 1)
    }

    /// World pose `(x, y, heading)` of the point `(s, d)`; `hint` is a nearby segment index.
    #[inline]
    pub fn pose(&self, s: f64, d: f64, hint: usize) -> (f64, f64, f64) {
        let i = self.segment_at(s, hint);
        let seg = &self.segments[i];
        seg.pose_local(self.wrap(s) - seg.s0, d)
    }

    /// Curvature of the centre line at `s`.
    #[inline]
    pub fn curvature_at(&self, s: f64, hint: usize) -> f64 {
        self.segments[self.segment_at(s, hint)].curvature
    }

    /// Projects a world point onto the track, walking from the segment `hint`.
    pub fn project(&self, x: f64, y: f64, hint: usize) -> Projection {
        let n = self.segments.len();
        let mut i = hint.min(n - 1);
        let mut came_from = usize::MAX;
        for _ in 0..n + 1 {
            let seg = &self.segments[i];
            let (u, d) = seg.local_coords(x, y);
            let next = if u < 0.0 {
                if i == 0 { n - 1 } else { i - 1 }
            } else if u > seg.len {
                if i + 1 == n { 0 } else { i + 1 }
            } else {
                return self.projection_in(i, u, d);
            };
            if next == came_from {
                // Between two segments' domains (outside a convex corner): take the nearer end.
                return self.projection_in(i, u.clamp(0.0, seg.len), d);
            }
            came_from = i;
            i = next;
        }
        let seg = &self.segments[i];
        let (u, d) = seg.local_coords(x, y);
        self.projection_in(i, u.clamp(0.0, seg.len), d)
    }

    fn projection_in(&self, i: usize, u: f64, d: f64) -> Projection {
        let seg = &self.segments[i];
        Projection {
            s: self.wrap(seg.s0 + u),
            d,
            segment: i,
            heading: seg.heading0 + seg.curvature * u,
        }
    }

    /// Outer-marker offsets `(right, left)` at `s`.
    #[inline]
    pub fn edges_at(&self, s: f64, hint: usize) -> (f64, f64) {
        let seg = &self.segments[self.segment_at(s, hint)];
        (seg.right_edge, seg.left_edge)
    }

    /// Sub-task section at `s`.
    pub fn section_at(&self, s: f64, hint: usize) -> Section {
        if self.merge.contains(self.wrap(s)) {
            Section::Merge
        } else if self.curvature_at(s, hint).abs() >= self.turn_curvature {
            Section::Turn
        } else {
            Section::Straight
        }
    }

    /// Fills `near` with the segments whose bounds come within `range` of `(x, y)`.
    pub fn segments_near(&self, x: f64, y: f64, range: f64, near: &mut Vec<usize>) {
        near.clear();
        for (i, seg) in self.segments.iter().enumerate() {
            let (dx, dy) = (seg.bound_x - x, seg.bound_y - y);
            let reach = range + seg.bound_r;
            if dx * dx + dy * dy <= reach * reach {
                near.push(i);
            }
        }
    }

    /// Distance along the unit ray `(rx, ry)` from `(ox, oy)` to the first outer marker,
    /// searching only the segments in `near`; `max_range` if none is closer.
    pub fn ray_to_edge(
        &self,
        ox: f64,
        oy: f64,
        rx: f64,
        ry: f64,
        near: &[usize],
        max_range: f64,
    ) -> f64 {
        let mut best = max_range;
        for &i in near {
            let seg = &self.segments[i];
            let (dx, dy) = (seg.bound_x - ox, seg.bound_y - oy);
            let dist = (dx * dx + dy * dy).sqrt();
            if dist - seg.bound_r > best {
                continue;
            }
            for e in [seg.left_edge, seg.right_edge] {
                if let Some(t) = seg.ray_hit_edge(ox, oy, rx, ry, e) {
                    best = best.min(t);
                }
            }
        }
        for &(x0, y0, x1, y1) in &self.ramp_ends {
            let (tx, ty) = (x1 - x0, y1 - y0);
            let denom = rx * ty - ry * tx;
            if denom.abs() < 1e-12 {
                continue;
            }
            let (wx, wy) = (x0 - ox, y0 - oy);
            let t = (wx * ty - wy * tx) / denom;
            let u = (wx * ry - wy * rx) / denom;
            if t > 0.0 && (0.0..=1.0).contains(&u) {
                best = best.min(t);
            }
        }
        best
    }
}

fn known_layouts() -> String {
    let mut s = LAYOUT_NAMES.join(", ");
    for (prefix, _) in SEEDED_LAYOUTS {
        s.push_str(&format!(", {prefix}SEED"));
    }
    s
}

/// The seeded layout families, named `FAMILY:SEED`.
#[derive(Clone, Copy, Debug, PartialEq)]
enum SeededLayout {
    Generated,
    Tight,
}

/// Each seeded family's name prefix: parsing and the "known layouts" message both read it.
const SEEDED_LAYOUTS: [(&str, SeededLayout); 2] = [
    ("generated:", SeededLayout::Generated),
    ("tight:", SeededLayout::Tight),
];

/// `name`'s family and its (unparsed) seed, if `name` is `FAMILY:SEED`.
fn seeded_layout(name: &str) -> Option<(SeededLayout, &str)> {
    SEEDED_LAYOUTS
        .into_iter()
        .find_map(|(prefix, family)| name.strip_prefix(prefix).map(|seed| (family, seed)))
}

/// Spacing of a [`SpeedProfile`]'s points along the loop (m).
const PROFILE_STEP: f64 = 2.0;

/// The highest speed at each point of the lap from which a driver can still slow to every
/// curve's limit ahead with deceleration `decel`, given a lateral-acceleration budget — every
/// curve on the loop ([`SpeedProfile::new`]) or only those within a sight distance
/// ([`SpeedProfile::within_sight`]).
#[derive(Clone, Debug)]
pub struct SpeedProfile {
    allowed: Vec<f64>,
}

impl SpeedProfile {
    pub fn new(track: &Track, lateral_accel: f64, decel: f64, v_max: f64) -> Self {
        let mut allowed = Self::curve_limits(track, lateral_accel, v_max);
        let n = allowed.len();
        for _ in 0..2 {
            for i in (0..n).rev() {
                let next = allowed[(i + 1) % n];
                let reach = (next * next + 2.0 * decel * PROFILE_STEP).sqrt();
                if reach < allowed[i] {
                    allowed[i] = reach;
                }
            }
        }
        SpeedProfile { allowed }
    }

    /// Like [`SpeedProfile::new`], but a curve counts only once it is at most `sight` metres
    /// ahead: a driver who sees no further slows for a corner from the point it comes into
    /// view, as hard as the budget `decel` then asks (the speed allowed jumps down there). A
    /// `sight` of at least the loop's length is [`SpeedProfile::new`], bit for bit.
    pub fn within_sight(
        track: &Track,
        lateral_accel: f64,
        decel: f64,
        v_max: f64,
        sight: f64,
    ) -> Self {
        if sight >= track.length {
            return Self::new(track, lateral_accel, decel, v_max);
        }
        let limits = Self::curve_limits(track, lateral_accel, v_max);
        let n = limits.len();
        let window = (sight / PROFILE_STEP).floor() as usize;
        let allowed = (0..n)
            .map(|i| {
                (0..=window).fold(v_max, |cap, ahead| {
                    let limit = limits[(i + ahead) % n];
                    if limit >= cap {
                        return cap;
                    }
                    let reach = (limit * limit + 2.0 * decel * PROFILE_STEP * ahead as f64).sqrt();
                    cap.min(reach)
                })
            })
            .collect();
        SpeedProfile { allowed }
    }

    /// Each point's own limit: the lateral-acceleration budget on the carriageway's inner
    /// edge, which has the tightest radius, capped at `v_max`.
    fn curve_limits(track: &Track, lateral_accel: f64, v_max: f64) -> Vec<f64> {
        let n = (track.length / PROFILE_STEP).ceil() as usize;
        let inner = track.half_width();
        (0..n)
            .map(|i| {
                let k = track.curvature_at(i as f64 * PROFILE_STEP, 0).abs();
                if k == 0.0 {
                    v_max
                } else {
                    let k_inner = k / (1.0 - k * inner).max(0.2);
                    (lateral_accel / k_inner).sqrt().min(v_max)
                }
            })
            .collect()
    }

    #[inline]
    pub fn at(&self, s: f64) -> f64 {
        let i = (s.max(0.0) / PROFILE_STEP) as usize % self.allowed.len();
        self.allowed[i]
    }
}

/// Normalises an angle to `(-π, π]`.
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    let mut a = a.rem_euclid(TAU);
    if a > PI {
        a -= TAU;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_named_layout_closes_and_has_turn_and_merge() {
        for name in LAYOUT_NAMES {
            let t = Track::named(name, 3, 4.0).expect(name);
            assert!(t.length > 1000.0, "{name} length {}", t.length);
            let turns = t
                .segments
                .iter()
                .filter(|s| s.curvature.abs() >= t.turn_curvature)
                .count();
            assert!(turns > 0, "{name} has no tight turn");
            assert!(
                t.segments.iter().any(|s| s.ramp),
                "{name} has no merge ramp"
            );
        }
    }

    #[test]
    fn generated_layouts_close_and_differ_by_seed() {
        let mut lengths = Vec::new();
        for seed in 0..40 {
            let t = Track::generated(seed, 3, 4.0).expect("generated track closes");
            assert!(t.segments.iter().any(|s| s.ramp));
            lengths.push(t.length);
        }
        lengths.sort_by(f64::total_cmp);
        lengths.dedup();
        assert_eq!(lengths.len(), 40, "40 seeds give 40 distinct circuits");
        let a = Track::named("generated:5", 3, 4.0).expect("by name");
        let b = Track::generated(5, 3, 4.0).expect("direct");
        assert_eq!(a.length, b.length);
    }

    #[test]
    fn tight_layouts_close_with_tight_corners_at_varied_distances() {
        let mut first_corners = Vec::new();
        for seed in 0..40 {
            let t = Track::named(&format!("tight:{seed}"), 3, 4.0).expect("tight track closes");
            assert!(
                t.segments.iter().any(|s| s.ramp),
                "tight:{seed} has no ramp"
            );
            let corners: Vec<&Segment> = t.segments.iter().filter(|s| s.curvature != 0.0).collect();
            assert_eq!(corners.len(), 4, "tight:{seed}: four 90° corners");
            for c in &corners {
                let radius = 1.0 / c.curvature.abs();
                assert!(
                    (35.0..120.0).contains(&radius),
                    "tight:{seed}: radius {radius}"
                );
                assert!(c.curvature > 0.0, "tight:{seed}: every corner turns left");
            }
            assert!(
                (350.0..700.0).contains(&corners[0].s0),
                "tight:{seed}: first corner at {} m",
                corners[0].s0
            );
            first_corners.push((corners[0].s0, corners[0].curvature));
        }
        first_corners.sort_by(|a, b| a.0.total_cmp(&b.0));
        first_corners.dedup();
        assert_eq!(
            first_corners.len(),
            40,
            "40 seeds give 40 distinct first corners"
        );
        // Each family draws from its own stream: the same seed is another track.
        let g = Track::named("generated:5", 3, 4.0).expect("generated");
        let t = Track::named("tight:5", 3, 4.0).expect("tight");
        assert_ne!(g.length, t.length);
        assert_eq!(t.name, "tight:5");
    }

    #[test]
    fn bad_tracks_are_clear_errors() {
        let e = Track::named("circuit", 0, 4.0).expect_err("zero lanes");
        assert!(e.to_string().contains("at least one lane"), "{e}");
        let e = Track::named("monza", 3, 4.0).expect_err("unknown");
        let msg = e.to_string();
        assert!(msg.contains("monza") && msg.contains("circuit"), "{msg}");
        let e = Track::named("generated:x", 3, 4.0).expect_err("bad seed");
        assert!(e.to_string().contains("generated:x"));
        let e = Track::named("tight:-1", 3, 4.0).expect_err("bad seed");
        let msg = e.to_string();
        assert!(
            msg.contains("tight:-1") && msg.contains("tight:SEED"),
            "{msg}"
        );
        assert!(Track::check_layout("tight:7").is_ok());
        assert!(Track::check_layout("tight:").is_err());
        let e = Track::named("oval", 3, f64::NAN).expect_err("nan width");
        assert!(e.to_string().contains("lane width"), "{e}");
    }

    #[test]
    fn project_inverts_pose_everywhere() {
        let t = Track::named("circuit", 3, 4.0).expect("circuit");
        let mut hint = 0;
        let mut s = 0.0;
        while s < t.length {
            for d in [-7.5, -2.0, 0.0, 3.3, 6.5] {
                let (x, y, _) = t.pose(s, d, hint);
                let p = t.project(x, y, hint);
                assert!(t.delta(s, p.s).abs() < 1e-6, "s {s} d {d}: got s {}", p.s);
                assert!((p.d - d).abs() < 1e-6, "s {s} d {d}: got d {}", p.d);
                hint = p.segment;
            }
            s += 3.7;
        }
    }

    #[test]
    fn ray_on_straight_hits_edges_at_closed_form_distance() {
        let t = Track::named("circuit", 3, 4.0).expect("circuit");
        let mut near = Vec::new();
        // On the first straight past the merge zone, lane 1 centre (d = 0), heading east.
        let (x, y, h) = t.pose(450.0, 0.0, 0);
        t.segments_near(x, y, 200.0, &mut near);
        let side = t.ray_to_edge(x, y, -h.sin(), h.cos(), &near, 200.0);
        assert!((side - 6.0).abs() < 1e-9, "left beam {side}");
        let a = 30f64.to_radians();
        let beam = t.ray_to_edge(x, y, (h + a).cos(), (h + a).sin(), &near, 200.0);
        assert!((beam - 6.0 / a.sin()).abs() < 1e-9, "30° beam {beam}");
        // Straight ahead, the beam meets the outer edge of the tight corner (R = 50 + 6).
        let ahead = t.ray_to_edge(x, y, h.cos(), h.sin(), &near, 200.0);
        let expected = 150.0 + (56.0f64.powi(2) - 50.0f64.powi(2)).sqrt();
        assert!(
            (ahead - expected).abs() < 1e-6,
            "ahead {ahead} vs {expected}"
        );
    }

    #[test]
    fn a_profile_within_sight_slows_for_a_corner_only_once_it_is_in_view() {
        let t = Track::named("circuit", 3, 4.0).expect("circuit");
        let (lat, decel, v_max, sight) = (4.0, 2.1, 34.5, 150.0);
        let seen = SpeedProfile::within_sight(&t, lat, decel, v_max, sight);
        // The circuit's tight corner: R = 50 m from s = 600 m after a straight; the limit is
        // set on the inner edge, 6 m (1.5 lanes of 4 m) inside the centre line.
        let corner = 600.0;
        assert!((t.curvature_at(corner + 1.0, 0) - 1.0 / 50.0).abs() < 1e-12);
        assert_eq!(t.curvature_at(corner - sight - 20.0, 0), 0.0);
        let v_corner = (lat * (50.0 - t.half_width())).sqrt();
        for before in [2.0, 40.0, 100.0, 148.0] {
            let expected = (v_corner * v_corner + 2.0 * decel * before).sqrt();
            let got = seen.at(corner - before);
            assert!(
                (got - expected).abs() < 1e-9,
                "{before} m before: {got} vs {expected}"
            );
        }
        // Out of sight the corner does not count; the whole-loop profile slows there already.
        let whole = SpeedProfile::new(&t, lat, decel, v_max);
        for before in [152.0, 200.0, 230.0] {
            assert_eq!(seen.at(corner - before), v_max, "{before} m before");
            assert!(whole.at(corner - before) < v_max, "{before} m before");
        }
        // A sight of the whole loop is the whole-loop profile, bit for bit.
        let all = SpeedProfile::within_sight(&t, lat, decel, v_max, t.length);
        assert_eq!(all.allowed, whole.allowed);
    }

    #[test]
    fn speed_profile_slows_before_the_tight_corner() {
        let t = Track::named("circuit", 3, 4.0).expect("circuit");
        let p = SpeedProfile::new(&t, 3.0, 2.0, 30.0);
        assert_eq!(p.at(100.0), 30.0);
        let corner = p.at(620.0);
        assert!(corner < 14.0, "corner {corner}");
        assert!(p.at(560.0) > corner && p.at(560.0) < 30.0);
    }
}
