//! A small drawing surface in world coordinates (y up) over an SVG document, shared by the
//! native environments' renderers.

use svg::Document;
use svg::node::Node;
use svg::node::element::{Circle, Line, Polygon, Rectangle, Text};

/// Height in pixels of the caption strip above the scene.
const CAPTION: f64 = 24.0;

/// An SVG canvas mapping a world rectangle onto `width` pixels, y pointing up.
pub(crate) struct Canvas {
    doc: Document,
    x0: f64,
    y1: f64,
    scale: f64,
}

impl Canvas {
    /// A canvas showing `x` by `y` of the world, `width` pixels wide, with a caption line on top.
    pub(crate) fn new(x: (f64, f64), y: (f64, f64), width: f64, caption: &str) -> Self {
        let scale = width / (x.1 - x.0);
        let height = (y.1 - y.0) * scale + CAPTION;
        let doc = Document::new()
            .set("viewBox", (0.0, 0.0, width, height))
            .set("width", width)
            .set("height", height)
            .set("font-family", "sans-serif")
            .add(
                Rectangle::new()
                    .set("width", width)
                    .set("height", height)
                    .set("fill", "white"),
            )
            .add(
                Text::new(caption)
                    .set("x", 6.0)
                    .set("y", 17.0)
                    .set("font-size", 14.0),
            );
        Self {
            doc,
            x0: x.0,
            y1: y.1,
            scale,
        }
    }

    fn px(&self, (x, y): (f64, f64)) -> (f64, f64) {
        (
            (x - self.x0) * self.scale,
            (self.y1 - y) * self.scale + CAPTION,
        )
    }

    fn add(&mut self, node: impl Into<Box<dyn Node>>) {
        self.doc.append(node);
    }

    /// A filled axis-aligned rectangle between two corners.
    pub(crate) fn rect(&mut self, a: (f64, f64), b: (f64, f64), fill: &str) {
        let (ax, ay) = self.px(a);
        let (bx, by) = self.px(b);
        self.add(
            Rectangle::new()
                .set("x", ax.min(bx))
                .set("y", ay.min(by))
                .set("width", (ax - bx).abs())
                .set("height", (ay - by).abs())
                .set("fill", fill),
        );
    }

    /// A filled disc of world radius `r`.
    pub(crate) fn circle(&mut self, c: (f64, f64), r: f64, fill: &str) {
        let (cx, cy) = self.px(c);
        self.add(
            Circle::new()
                .set("cx", cx)
                .set("cy", cy)
                .set("r", r * self.scale)
                .set("fill", fill),
        );
    }

    /// A straight line, `width` pixels wide, dashed if asked.
    pub(crate) fn line(
        &mut self,
        a: (f64, f64),
        b: (f64, f64),
        stroke: &str,
        width: f64,
        dashed: bool,
    ) {
        let (ax, ay) = self.px(a);
        let (bx, by) = self.px(b);
        let mut line = Line::new()
            .set("x1", ax)
            .set("y1", ay)
            .set("x2", bx)
            .set("y2", by)
            .set("stroke", stroke)
            .set("stroke-width", width);
        if dashed {
            line = line.set("stroke-dasharray", "6 4");
        }
        self.add(line);
    }

    /// A filled polygon through world points.
    pub(crate) fn polygon(&mut self, points: &[(f64, f64)], fill: &str) {
        let points: Vec<String> = points
            .iter()
            .map(|&p| {
                let (x, y) = self.px(p);
                format!("{x:.2},{y:.2}")
            })
            .collect();
        self.add(
            Polygon::new()
                .set("points", points.join(" "))
                .set("fill", fill),
        );
    }

    /// A label whose baseline starts at a world point.
    pub(crate) fn text(&mut self, at: (f64, f64), size: f64, label: &str) {
        let (x, y) = self.px(at);
        self.add(
            Text::new(label)
                .set("x", x)
                .set("y", y)
                .set("font-size", size),
        );
    }

    /// The finished document.
    pub(crate) fn finish(self) -> String {
        self.doc.to_string()
    }
}
