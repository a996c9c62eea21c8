//! Inline SVG plots for the HTML report: small, dependency-free, deterministic (the same
//! artifacts give the same bytes). Each function returns one `<svg>` element with its axes,
//! ticks and labels; the report embeds them, so the page needs no network and no script.

use std::fmt::Write;

const W: f64 = 560.0;
const H: f64 = 300.0;
const MARGIN: f64 = 48.0;

pub fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// A "nice" tick step for a range (1, 2 or 5 times a power of ten).
fn tick_step(range: f64) -> f64 {
    if !(range > 0.0) || !range.is_finite() {
        return 1.0;
    }
    let raw = range / 5.0;
    let p = 10f64.powf(raw.log10().floor());
    let m = raw / p;
    p * if m < 1.5 {
        1.0
    } else if m < 3.5 {
        2.0
    } else if m < 7.5 {
        5.0
    } else {
        10.0
    }
}

/// Linear map of a data range onto the plot area.
struct Axes {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    /// Keep one data unit equally long on both axes (maps, images).
    equal: bool,
}

impl Axes {
    fn new(mut x0: f64, mut x1: f64, mut y0: f64, mut y1: f64, equal: bool) -> Axes {
        if !(x1 > x0) {
            x1 = x0 + 1.0;
        }
        if !(y1 > y0) {
            y1 = y0 + 1.0;
        }
        if equal {
            // Grow the shorter range so both axes have the same scale.
            let (pw, ph) = (W - 2.0 * MARGIN, H - 2.0 * MARGIN);
            let s = ((x1 - x0) / pw).max((y1 - y0) / ph);
            let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
            x0 = cx - 0.5 * s * pw;
            x1 = cx + 0.5 * s * pw;
            y0 = cy - 0.5 * s * ph;
            y1 = cy + 0.5 * s * ph;
        }
        Axes {
            x0,
            x1,
            y0,
            y1,
            equal,
        }
    }
    fn x(&self, v: f64) -> f64 {
        MARGIN + (v - self.x0) / (self.x1 - self.x0) * (W - 2.0 * MARGIN)
    }
    /// Data y up (plots) unless the axes are an image's (y down).
    fn y(&self, v: f64, down: bool) -> f64 {
        let t = (v - self.y0) / (self.y1 - self.y0);
        if down {
            MARGIN + t * (H - 2.0 * MARGIN)
        } else {
            H - MARGIN - t * (H - 2.0 * MARGIN)
        }
    }
    fn frame(&self, out: &mut String, title: &str, xlabel: &str, ylabel: &str, down: bool) {
        self.frame_with(out, title, xlabel, ylabel, down, true);
    }
    /// The frame, with numbered x ticks or without (where the caller labels the x axis).
    fn frame_with(
        &self,
        out: &mut String,
        title: &str,
        xlabel: &str,
        ylabel: &str,
        down: bool,
        x_ticks: bool,
    ) {
        let _ = write!(
            out,
            r##"<rect x="{m}" y="{m}" width="{w}" height="{h}" fill="none" stroke="#888"/>"##,
            m = MARGIN,
            w = W - 2.0 * MARGIN,
            h = H - 2.0 * MARGIN
        );
        let xs = tick_step(self.x1 - self.x0);
        let mut t = (self.x0 / xs).ceil() * xs;
        while x_ticks && t <= self.x1 + 1e-9 {
            let px = self.x(t);
            let _ = write!(
                out,
                r##"<line x1="{px:.1}" y1="{b:.1}" x2="{px:.1}" y2="{b2:.1}" stroke="#888"/><text x="{px:.1}" y="{ty:.1}" font-size="10" text-anchor="middle">{}</text>"##,
                fmt_tick(t, xs),
                b = H - MARGIN,
                b2 = H - MARGIN + 4.0,
                ty = H - MARGIN + 15.0
            );
            t += xs;
        }
        let ys = tick_step(self.y1 - self.y0);
        let mut t = (self.y0 / ys).ceil() * ys;
        while t <= self.y1 + 1e-9 {
            let py = self.y(t, down);
            let _ = write!(
                out,
                r##"<line x1="{a:.1}" y1="{py:.1}" x2="{m:.1}" y2="{py:.1}" stroke="#888"/><text x="{tx:.1}" y="{ty:.1}" font-size="10" text-anchor="end">{}</text>"##,
                fmt_tick(t, ys),
                a = MARGIN - 4.0,
                m = MARGIN,
                tx = MARGIN - 6.0,
                ty = py + 3.0
            );
            t += ys;
        }
        let _ = write!(
            out,
            r##"<text x="{cx}" y="18" font-size="13" text-anchor="middle" font-weight="bold">{}</text><text x="{cx}" y="{by}" font-size="11" text-anchor="middle">{}</text><text x="12" y="{cy}" font-size="11" text-anchor="middle" transform="rotate(-90 12 {cy})">{}</text>"##,
            esc(title),
            esc(xlabel),
            esc(ylabel),
            cx = W / 2.0,
            by = H - 8.0,
            cy = H / 2.0
        );
        let _ = self.equal;
    }
}

fn fmt_tick(v: f64, step: f64) -> String {
    let digits = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil() as usize
    };
    // A tick at zero reached by adding steps can be -1e-17: printed "-0".
    let v = if v.abs() < 1e-9 * step { 0.0 } else { v };
    format!("{v:.digits$}")
}

fn open() -> String {
    format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif">"#
    )
}

/// A histogram of `values` over [0, max] (or their range) in `bins` bins.
pub fn histogram(
    title: &str,
    xlabel: &str,
    values: &[f64],
    bins: usize,
    max: Option<f64>,
) -> String {
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let lo = finite
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min)
        .min(0.0);
    let hi = max.unwrap_or_else(|| finite.iter().copied().fold(0.0, f64::max));
    let bins = bins.max(1);
    let width = ((hi - lo) / bins as f64).max(1e-12);
    let mut counts = vec![0usize; bins];
    for v in &finite {
        let k = (((v - lo) / width) as usize).min(bins - 1);
        counts[k] += 1;
    }
    let top = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    let ax = Axes::new(lo, lo + width * bins as f64, 0.0, top * 1.05, false);
    let mut s = open();
    for (k, &c) in counts.iter().enumerate() {
        let (xa, xb) = (
            ax.x(lo + width * k as f64),
            ax.x(lo + width * (k + 1) as f64),
        );
        let (ya, yb) = (ax.y(c as f64, false), ax.y(0.0, false));
        let _ = write!(
            s,
            r##"<rect x="{xa:.1}" y="{ya:.1}" width="{:.1}" height="{:.1}" fill="#4a7fb5"/>"##,
            (xb - xa - 0.5).max(0.5),
            yb - ya
        );
    }
    ax.frame(&mut s, title, xlabel, "count", false);
    s.push_str("</svg>");
    s
}

/// Image names under bars are drawn for at most this many bars (every k-th beyond it); each
/// bar also carries its name and value as a tooltip.
const MAX_BAR_LABELS: usize = 30;

/// Bars, one per label (`labels[k]` names bar k; every k-th name shown when many, each bar's
/// name and value in its tooltip). A missing value leaves its slot empty, its name marked
/// with "(-)".
pub fn bars(title: &str, ylabel: &str, labels: &[String], values: &[Option<f64>]) -> String {
    let n = values.len().max(1);
    let top = values
        .iter()
        .flatten()
        .copied()
        .fold(0.0, f64::max)
        .max(1e-9);
    let ax = Axes::new(0.0, n as f64, 0.0, top * 1.1, false);
    let mut s = open();
    let label = |k: usize| labels.get(k).cloned().unwrap_or_else(|| k.to_string());
    for (k, v) in values.iter().enumerate() {
        let Some(v) = v else { continue };
        let (xa, xb) = (ax.x(k as f64 + 0.1), ax.x(k as f64 + 0.9));
        let (ya, yb) = (ax.y(*v, false), ax.y(0.0, false));
        let _ = write!(
            s,
            r##"<rect x="{xa:.1}" y="{ya:.1}" width="{:.1}" height="{:.1}" fill="#d08c3a"><title>{}: {v:.3}</title></rect>"##,
            xb - xa,
            yb - ya,
            esc(&label(k))
        );
    }
    // The names replace the index ticks: rotated under the bars, every k-th when many.
    let step = values.len().div_ceil(MAX_BAR_LABELS).max(1);
    let mut names = String::new();
    for k in (0..values.len()).step_by(step) {
        let (x, y) = (ax.x(k as f64 + 0.5), H - MARGIN + 4.0);
        let mark = if values[k].is_none() { " (-)" } else { "" };
        let _ = write!(
            names,
            r##"<text x="{x:.1}" y="{y:.1}" font-size="8" text-anchor="end" transform="rotate(-60 {x:.1} {y:.1})">{}{mark}</text>"##,
            esc(&label(k))
        );
    }
    ax.frame_with(&mut s, title, "", ylabel, false, false);
    s.push_str(&names);
    s.push_str("</svg>");
    s
}

/// Residual vectors at their image positions, scaled by `scale`, in an image of size w x h:
/// the plot is the image (its border drawn, v downwards, one pixel as long on both axes), and
/// an arrow that would leave it is cut at its border.
pub fn quiver(title: &str, w: f64, h: f64, arrows: &[([f64; 2], [f64; 2])], scale: f64) -> String {
    let ax = Axes::new(0.0, w, 0.0, h, true);
    let mut s = open();
    let _ = write!(
        s,
        r##"<clipPath id="image-area"><rect x="{x:.1}" y="{y:.1}" width="{cw:.1}" height="{ch:.1}"/></clipPath><rect x="{x:.1}" y="{y:.1}" width="{cw:.1}" height="{ch:.1}" fill="#f6f6f6" stroke="#333"/><g clip-path="url(#image-area)">"##,
        x = ax.x(0.0),
        y = ax.y(0.0, true),
        cw = ax.x(w) - ax.x(0.0),
        ch = ax.y(h, true) - ax.y(0.0, true)
    );
    for (p, r) in arrows {
        let (x0, y0) = (ax.x(p[0]), ax.y(p[1], true));
        let (x1, y1) = (ax.x(p[0] + scale * r[0]), ax.y(p[1] + scale * r[1], true));
        let _ = write!(
            s,
            r##"<line x1="{x0:.1}" y1="{y0:.1}" x2="{x1:.1}" y2="{y1:.1}" stroke="#b03030" stroke-width="0.7"/>"##
        );
    }
    s.push_str("</g>");
    ax.frame(
        &mut s,
        title,
        &format!("u (px), image {w:.0} x {h:.0}"),
        "v (px)",
        true,
    );
    s.push_str("</svg>");
    s
}

/// A map: grey points, and cameras as dots with a short line along their optical axis.
pub fn map(
    title: &str,
    xlabel: &str,
    ylabel: &str,
    points: &[[f64; 2]],
    cameras: &[([f64; 2], [f64; 2])],
) -> String {
    // The range: the points' 2nd to 98th percentiles (a few far outliers would shrink the
    // scene to a dot) and every camera; points outside are not drawn.
    let pct = |k: usize, q: f64| -> Option<f64> {
        let mut v: Vec<f64> = points
            .iter()
            .map(|p| p[k])
            .filter(|x| x.is_finite())
            .collect();
        v.sort_by(|a, b| a.total_cmp(b));
        (!v.is_empty()).then(|| v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)])
    };
    let (mut x0, mut x1, mut y0, mut y1) = (
        pct(0, 0.02).unwrap_or(f64::INFINITY),
        pct(0, 0.98).unwrap_or(f64::NEG_INFINITY),
        pct(1, 0.02).unwrap_or(f64::INFINITY),
        pct(1, 0.98).unwrap_or(f64::NEG_INFINITY),
    );
    for c in cameras {
        x0 = x0.min(c.0[0]);
        x1 = x1.max(c.0[0]);
        y0 = y0.min(c.0[1]);
        y1 = y1.max(c.0[1]);
    }
    let ax = Axes::new(x0, x1, y0, y1, true);
    let mut s = open();
    for p in points
        .iter()
        .filter(|p| (ax.x0..=ax.x1).contains(&p[0]) && (ax.y0..=ax.y1).contains(&p[1]))
    {
        let _ = write!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="0.8" fill="#777"/>"##,
            ax.x(p[0]),
            ax.y(p[1], false)
        );
    }
    let len = 0.06 * (x1 - x0).max(y1 - y0);
    for (c, d) in cameras {
        let (cx, cy) = (ax.x(c[0]), ax.y(c[1], false));
        let (ex, ey) = (ax.x(c[0] + len * d[0]), ax.y(c[1] + len * d[1], false));
        let _ = write!(
            s,
            r##"<line x1="{cx:.1}" y1="{cy:.1}" x2="{ex:.1}" y2="{ey:.1}" stroke="#2a8a2a"/><circle cx="{cx:.1}" cy="{cy:.1}" r="2.5" fill="#2a8a2a"/>"##
        );
    }
    ax.frame(&mut s, title, xlabel, ylabel, false);
    let (lx, ly) = (W - MARGIN - 150.0, MARGIN + 12.0);
    let _ = write!(
        s,
        r##"<g font-size="10"><rect x="{bx:.1}" y="{by:.1}" width="148" height="32" fill="white" fill-opacity="0.85" stroke="#bbb"/><circle cx="{lx:.1}" cy="{ly:.1}" r="2" fill="#777"/><text x="{tx:.1}" y="{t1:.1}">scene points</text><circle cx="{lx:.1}" cy="{l2:.1}" r="2.5" fill="#2a8a2a"/><line x1="{lx:.1}" y1="{l2:.1}" x2="{ex:.1}" y2="{l2:.1}" stroke="#2a8a2a"/><text x="{tx:.1}" y="{t2:.1}">camera, optical axis</text></g>"##,
        bx = lx - 8.0,
        by = ly - 10.0,
        tx = lx + 18.0,
        t1 = ly + 3.0,
        l2 = ly + 14.0,
        t2 = ly + 17.0,
        ex = lx + 12.0
    );
    s.push_str("</svg>");
    s
}

/// A Markdown table (as `compare.md` writes them) as an HTML table; other lines as paragraphs
/// and headings.
pub fn markdown_to_html(md: &str) -> String {
    let mut out = String::new();
    let mut in_table = false;
    for line in md.lines() {
        let t = line.trim();
        if t.starts_with('|') {
            let cells: Vec<&str> = t.trim_matches('|').split('|').map(str::trim).collect();
            if cells
                .iter()
                .all(|c| c.chars().all(|ch| ch == '-' || ch == ':'))
            {
                continue;
            }
            if !in_table {
                out.push_str("<table>");
                in_table = true;
                out.push_str("<tr>");
                for c in &cells {
                    let _ = write!(out, "<th>{}</th>", esc(c));
                }
                out.push_str("</tr>");
                continue;
            }
            out.push_str("<tr>");
            for c in &cells {
                let _ = write!(out, "<td>{}</td>", esc(c));
            }
            out.push_str("</tr>");
            continue;
        }
        if in_table {
            out.push_str("</table>");
            in_table = false;
        }
        if let Some(h) = t.strip_prefix("## ") {
            let _ = write!(out, "<h3>{}</h3>", esc(h));
        } else if !t.is_empty() {
            let _ = write!(out, "<p>{}</p>", esc(t));
        }
    }
    if in_table {
        out.push_str("</table>");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_are_well_formed_and_markdown_tables_convert() {
        let h = histogram("t", "x", &[0.1, 0.2, 0.2, 5.0, f64::NAN], 10, Some(1.0));
        assert!(h.starts_with("<svg") && h.ends_with("</svg>"));
        assert_eq!(h.matches("<rect").count(), 11); // 10 bins + the frame
        let t = markdown_to_html("## A\n\n| a | b |\n| --- | ---: |\n| 1 | 2 |\n\ntext");
        assert_eq!(
            t,
            "<h3>A</h3><table><tr><th>a</th><th>b</th></tr><tr><td>1</td><td>2</td></tr></table><p>text</p>"
        );
        let names: Vec<String> = ["a.png", "b<1>.png", "c.png"].map(String::from).to_vec();
        let b = bars("t", "y", &names, &[Some(1.0), None, Some(2.0)]);
        assert!(b.starts_with("<svg") && b.ends_with("</svg>"));
        assert!(b.contains("<title>a.png: 1.000</title>") && b.contains("b&lt;1&gt;.png (-)"));
        assert_eq!(b.matches("<rect").count(), 3); // 2 bars + the frame
        let q = quiver("t", 640.0, 480.0, &[([10.0, 10.0], [1.0, 0.0])], 20.0);
        assert!(q.contains("clip-path") && q.contains("image 640 x 480"));
        let m = map(
            "t",
            "x",
            "y",
            &[[0.0, 0.0], [1.0, 1.0]],
            &[([0.5, 0.5], [0.0, 1.0])],
        );
        assert!(m.contains("scene points") && m.contains("camera, optical axis"));
        assert_eq!(tick_step(10.0), 2.0);
        assert_eq!(tick_step(0.7), 0.1);
        assert_eq!(fmt_tick(-1e-17, 200.0), "0");
    }
}
