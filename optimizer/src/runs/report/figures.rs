//! The figures, each drawn once by code generic over the plotters backend
//! and saved as PNG and SVG.
//!
//! * [`ArchiveMap`]: CVT cells as Voronoi regions (exact polygons, clipped
//!   to the descriptor bounds) or grid cells, coloured by fitness; 1-D
//!   descriptors as a strip; more than 2 dimensions as small multiples of
//!   every pair of dimensions (each elite a dot at its descriptor).
//! * [`Curves`]: metric panels against env steps, one line per run, or the
//!   median with the interquartile band per group of runs.
//! * [`Profile`]: elites at or above each fitness threshold.

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::qd::archive::Tessellation;

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct FigureError {
    pub path: String,
    pub message: String,
}

const FONT: &str = "sans-serif";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded DejaVu Sans: figures render the same everywhere and
        // need no system fonts.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
}

/// Something drawable on any backend.
pub trait Figure {
    /// Pixel size of the figure.
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String>;
}

fn err<E: std::fmt::Debug>(e: E) -> String {
    format!("{e:?}")
}

/// Writes `stem.png` and `stem.svg`; returns both paths.
pub fn save(figure: &impl Figure, stem: &Path) -> Result<[PathBuf; 2], FigureError> {
    register_font();
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    let fail = |p: &Path, message: String| FigureError {
        path: p.display().to_string(),
        message,
    };
    {
        let root = BitMapBackend::new(&png, figure.size()).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(&png, err(e)))?;
        figure.draw(&root).map_err(|m| fail(&png, m))?;
        root.present().map_err(|e| fail(&png, err(e)))?;
    }
    {
        let root = SVGBackend::new(&svg, figure.size()).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(&svg, err(e)))?;
        figure.draw(&root).map_err(|m| fail(&svg, m))?;
        root.present().map_err(|e| fail(&svg, err(e)))?;
    }
    Ok([png, svg])
}

/// Axis labels: plain up to 10^5, then 1.2e6 style.
fn short(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1e5 {
        format!("{v:.1e}")
    } else if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

fn fitness_color(f: f64, lo: f64, hi: f64) -> RGBColor {
    let t = if hi > lo { (f - lo) / (hi - lo) } else { 0.5 };
    ViridisRGB.get_color(t.clamp(0.0, 1.0) as f32)
}

const EMPTY: RGBColor = RGBColor(235, 235, 235);

/// One elite as the map needs it.
#[derive(Clone, Debug)]
pub struct MapElite {
    pub cell: usize,
    pub descriptor: Vec<f32>,
    pub fitness: f64,
    pub association: Option<u32>,
}

/// What colours the cells.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ColorBy {
    Fitness,
    /// CCQD: the associated representation (the paper's Figure 4b), one colour each.
    Representation,
}

/// The archive heatmap.
pub struct ArchiveMap<'a> {
    pub title: String,
    pub tessellation: &'a Tessellation,
    /// Descriptor bounds per dimension.
    pub low: Vec<f64>,
    pub high: Vec<f64>,
    pub elites: Vec<MapElite>,
    pub names: Vec<String>,
    pub color_by: ColorBy,
}

impl<'a> ArchiveMap<'a> {
    /// A copy of the map's data (to draw it coloured another way).
    pub fn clone_parts(&self) -> ArchiveMap<'a> {
        ArchiveMap {
            title: self.title.clone(),
            tessellation: self.tessellation,
            low: self.low.clone(),
            high: self.high.clone(),
            elites: self.elites.clone(),
            names: self.names.clone(),
            color_by: self.color_by,
        }
    }

    fn color(&self, e: &MapElite, lo: f64, hi: f64) -> RGBColor {
        match (self.color_by, e.association) {
            (ColorBy::Representation, Some(a)) => {
                let c = Palette99::pick(a as usize).to_rgba();
                RGBColor(c.0, c.1, c.2)
            }
            (ColorBy::Representation, None) => RGBColor(120, 120, 120),
            (ColorBy::Fitness, _) => fitness_color(e.fitness, lo, hi),
        }
    }

    fn fitness_range(&self) -> (f64, f64) {
        self.elites
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), e| {
                (lo.min(e.fitness), hi.max(e.fitness))
            })
    }

    /// The elite per cell (None = empty); of several (a DNS population's), the fittest.
    fn cell_elites(&self) -> Vec<Option<&MapElite>> {
        let mut f: Vec<Option<&MapElite>> = vec![None; self.tessellation.num_cells()];
        for e in &self.elites {
            if let Some(slot) = f.get_mut(e.cell) {
                if slot.is_none_or(|s| e.fitness > s.fitness) {
                    *slot = Some(e);
                }
            }
        }
        f
    }

    /// How the map is drawn, for captions: "Voronoi cells", "grid", or the projection.
    pub fn method(&self) -> &'static str {
        match (self.tessellation, self.tessellation.dim()) {
            (_, d) if d > 2 => "pairwise projections of the elites' descriptors (small multiples)",
            (Tessellation::Cvt { .. }, 1) => "CVT cells as intervals of the 1-D descriptor",
            (Tessellation::Cvt { .. }, _) => "CVT cells as Voronoi regions",
            (Tessellation::Grid { .. }, _) => "grid cells",
        }
    }
}

/// The convex Voronoi region of `centroids[k]` inside the box, by clipping
/// the box with the bisector half-plane of every other centroid.
pub fn voronoi_region(
    centroids: &[Vec<f32>],
    k: usize,
    lo: [f64; 2],
    hi: [f64; 2],
) -> Vec<(f64, f64)> {
    let mut poly = vec![
        (lo[0], lo[1]),
        (hi[0], lo[1]),
        (hi[0], hi[1]),
        (lo[0], hi[1]),
    ];
    let c = (centroids[k][0] as f64, centroids[k][1] as f64);
    for (j, o) in centroids.iter().enumerate() {
        if j == k || poly.is_empty() {
            continue;
        }
        let o = (o[0] as f64, o[1] as f64);
        // Keep points p with |p - c|^2 <= |p - o|^2, i.e. (o - c) . p <= (|o|^2 - |c|^2) / 2.
        let n = (o.0 - c.0, o.1 - c.1);
        let b = (o.0 * o.0 + o.1 * o.1 - c.0 * c.0 - c.1 * c.1) / 2.0;
        let side = |p: (f64, f64)| n.0 * p.0 + n.1 * p.1 - b;
        let mut out = Vec::with_capacity(poly.len() + 1);
        for i in 0..poly.len() {
            let (p, q) = (poly[i], poly[(i + 1) % poly.len()]);
            let (sp, sq) = (side(p), side(q));
            if sp <= 0.0 {
                out.push(p);
            }
            if (sp <= 0.0) != (sq <= 0.0) {
                let t = sp / (sp - sq);
                out.push((p.0 + t * (q.0 - p.0), p.1 + t * (q.1 - p.1)));
            }
        }
        poly = out;
    }
    poly
}

impl Figure for ArchiveMap<'_> {
    fn size(&self) -> (u32, u32) {
        match self.tessellation.dim() {
            1 => (900, 260),
            2 => (760, 700),
            d => {
                let pairs = d * (d - 1) / 2;
                let cols = pairs.min(3) as u32;
                let rows = pairs.div_ceil(3) as u32;
                (330 * cols, 330 * rows + 40)
            }
        }
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let (flo, fhi) = self.fitness_range();
        let caption = match self.color_by {
            ColorBy::Fitness => format!(
                "{}: fitness (viridis {:.1} .. {:.1}); grey = empty",
                self.title, flo, fhi
            ),
            ColorBy::Representation => format!(
                "{}: associated representation (one colour each); light grey = empty",
                self.title
            ),
        };
        let dim = self.tessellation.dim();
        let cells = self.cell_elites();
        let name = |i: usize| self.names.get(i).cloned().unwrap_or(format!("d{i}"));
        if dim > 2 {
            let (title, body) = root.split_vertically(40);
            title
                .titled(&format!("{caption}; {}", self.method()), (FONT, 16))
                .map_err(err)?;
            let pairs: Vec<(usize, usize)> = (0..dim)
                .flat_map(|i| (i + 1..dim).map(move |j| (i, j)))
                .collect();
            let cols = pairs.len().min(3);
            let rows = pairs.len().div_ceil(3);
            let panels = body.split_evenly((rows, cols));
            for (&(i, j), panel) in pairs.iter().zip(panels.iter()) {
                let mut chart = ChartBuilder::on(panel)
                    .margin(8)
                    .x_label_area_size(30)
                    .y_label_area_size(40)
                    .build_cartesian_2d(self.low[i]..self.high[i], self.low[j]..self.high[j])
                    .map_err(err)?;
                chart
                    .configure_mesh()
                    .disable_mesh()
                    .x_desc(name(i))
                    .y_desc(name(j))
                    .label_style((FONT, 12))
                    .draw()
                    .map_err(err)?;
                let mut sorted = self.elites.clone();
                sorted.sort_by(|a, b| a.fitness.total_cmp(&b.fitness)); // best on top
                chart
                    .draw_series(sorted.iter().map(|e| {
                        Circle::new(
                            (e.descriptor[i] as f64, e.descriptor[j] as f64),
                            3,
                            self.color(e, flo, fhi).filled(),
                        )
                    }))
                    .map_err(err)?;
            }
            return Ok(());
        }
        let (x0, x1) = (self.low[0], self.high[0]);
        let (y0, y1) = if dim == 2 {
            (self.low[1], self.high[1])
        } else {
            (0.0, 1.0)
        };
        let mut chart = ChartBuilder::on(root)
            .caption(&caption, (FONT, 16))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(if dim == 2 { 45 } else { 10 })
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        let mut mesh = chart.configure_mesh();
        mesh.disable_mesh().x_desc(name(0)).label_style((FONT, 12));
        if dim == 2 {
            mesh.y_desc(name(1));
        } else {
            mesh.disable_y_axis();
        }
        mesh.draw().map_err(err)?;
        let color = |c: usize| match cells[c] {
            Some(e) => self.color(e, flo, fhi),
            None => EMPTY,
        };
        match self.tessellation {
            Tessellation::Cvt { centroids } if dim == 2 => {
                for k in 0..centroids.len() {
                    let poly = voronoi_region(centroids, k, [x0, y0], [x1, y1]);
                    if poly.len() < 3 {
                        continue;
                    }
                    chart
                        .draw_series(std::iter::once(Polygon::new(
                            poly.clone(),
                            color(k).filled(),
                        )))
                        .map_err(err)?;
                    let mut ring = poly;
                    ring.push(ring[0]);
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            ring,
                            WHITE.stroke_width(1),
                        )))
                        .map_err(err)?;
                }
            }
            Tessellation::Cvt { centroids } => {
                // 1-D: each cell spans the midpoints to its neighbours.
                let mut order: Vec<usize> = (0..centroids.len()).collect();
                order.sort_by(|&a, &b| centroids[a][0].total_cmp(&centroids[b][0]));
                for (r, &k) in order.iter().enumerate() {
                    let c = centroids[k][0] as f64;
                    let left = if r == 0 {
                        x0
                    } else {
                        (c + centroids[order[r - 1]][0] as f64) / 2.0
                    };
                    let right = if r + 1 == order.len() {
                        x1
                    } else {
                        (c + centroids[order[r + 1]][0] as f64) / 2.0
                    };
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [(left, 0.0), (right, 1.0)],
                            color(k).filled(),
                        )))
                        .map_err(err)?;
                }
            }
            Tessellation::Grid { cells: bins, .. } => {
                let nx = bins[0];
                let ny = if dim == 2 { bins[1] } else { 1 };
                for c in 0..nx * ny {
                    let (ix, iy) = if dim == 2 { (c / ny, c % ny) } else { (c, 0) };
                    let (wx, wy) = ((x1 - x0) / nx as f64, (y1 - y0) / ny as f64);
                    let a = (x0 + ix as f64 * wx, y0 + iy as f64 * wy);
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [a, (a.0 + wx, a.1 + wy)],
                            color(c).filled(),
                        )))
                        .map_err(err)?;
                }
            }
        }
        Ok(())
    }
}

/// One line of a metric panel: env steps -> value.
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Interquartile band (lower, upper) at each x, for grouped runs.
    pub band: Option<(Vec<f64>, Vec<f64>)>,
}

/// Panels of metrics against env steps.
pub struct Curves {
    pub title: String,
    /// (panel title, its series).
    pub panels: Vec<(String, Vec<Series>)>,
}

impl Figure for Curves {
    fn size(&self) -> (u32, u32) {
        (460 * self.panels.len() as u32, 420)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let (title, body) = root.split_vertically(34);
        title.titled(&self.title, (FONT, 17)).map_err(err)?;
        let areas = body.split_evenly((1, self.panels.len()));
        for ((name, series), area) in self.panels.iter().zip(areas.iter()) {
            let finite = |v: &f64| v.is_finite();
            let xs = series
                .iter()
                .flat_map(|s| s.x.iter().copied())
                .filter(finite);
            let ys = series.iter().flat_map(|s| {
                s.y.iter()
                    .chain(s.band.iter().flat_map(|(l, u)| l.iter().chain(u)))
                    .copied()
            });
            let (xmax, (ylo, yhi)) = (
                xs.fold(1.0f64, f64::max),
                ys.filter(finite)
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                        (a.min(v), b.max(v))
                    }),
            );
            let (ylo, yhi) = if ylo.is_finite() && yhi > ylo {
                let pad = 0.05 * (yhi - ylo);
                (ylo - pad, yhi + pad)
            } else if ylo.is_finite() {
                (ylo - 1.0, ylo + 1.0)
            } else {
                (0.0, 1.0)
            };
            let mut chart = ChartBuilder::on(area)
                .caption(name, (FONT, 15))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(65)
                .build_cartesian_2d(0.0..xmax, ylo..yhi)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("env steps")
                .x_label_formatter(&|v| short(*v))
                .y_label_formatter(&|v| short(*v))
                .label_style((FONT, 11))
                .draw()
                .map_err(err)?;
            for (k, s) in series.iter().enumerate() {
                let color = Palette99::pick(k).to_rgba();
                if let Some((lo, hi)) = &s.band {
                    let mut poly: Vec<(f64, f64)> =
                        s.x.iter().copied().zip(hi.iter().copied()).collect();
                    poly.extend(s.x.iter().copied().zip(lo.iter().copied()).rev());
                    chart
                        .draw_series(std::iter::once(Polygon::new(poly, color.mix(0.2).filled())))
                        .map_err(err)?;
                }
                chart
                    .draw_series(LineSeries::new(
                        s.x.iter().copied().zip(s.y.iter().copied()),
                        color.stroke_width(2),
                    ))
                    .map_err(err)?
                    .label(s.label.clone())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font((FONT, 12))
                .draw()
                .map_err(err)?;
        }
        Ok(())
    }
}

/// The archive profile: elites with fitness >= threshold.
pub struct Profile {
    pub title: String,
    /// (threshold, count), thresholds ascending.
    pub points: Vec<(f64, usize)>,
}

impl Figure for Profile {
    fn size(&self) -> (u32, u32) {
        (640, 420)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let (x0, x1) = match (self.points.first(), self.points.last()) {
            (Some(a), Some(b)) if b.0 > a.0 => (a.0, b.0),
            (Some(a), _) => (a.0 - 1.0, a.0 + 1.0),
            _ => (0.0, 1.0),
        };
        let ymax = self.points.iter().map(|p| p.1).max().unwrap_or(1).max(1) as f64;
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, (FONT, 16))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(x0..x1, 0.0..ymax * 1.05)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("fitness threshold")
            .y_desc("elites at or above")
            .label_style((FONT, 11))
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                self.points.iter().map(|&(t, n)| (t, n as f64)),
                BLUE.stroke_width(2),
            ))
            .map_err(err)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voronoi_regions_tile_the_box() {
        let centroids: Vec<Vec<f32>> = (0..20)
            .map(|i| {
                vec![
                    ((i * 7) % 20) as f32 / 20.0 + 0.02,
                    ((i * 13) % 20) as f32 / 20.0 + 0.01,
                ]
            })
            .collect();
        let area = |p: &[(f64, f64)]| {
            let n = p.len();
            (0..n)
                .map(|i| p[i].0 * p[(i + 1) % n].1 - p[(i + 1) % n].0 * p[i].1)
                .sum::<f64>()
                .abs()
                / 2.0
        };
        let total: f64 = (0..20)
            .map(|k| area(&voronoi_region(&centroids, k, [0.0, 0.0], [1.0, 1.0])))
            .sum();
        assert!(
            (total - 1.0).abs() < 1e-9,
            "regions cover the unit box once: {total}"
        );
    }
}
