//! Results drawn from aggregated series: charts (SVG, pgfplots, CSV), summary tables (JSON,
//! booktabs, CSV), and the LaTeX both share.

pub mod chart;
pub mod latex;
pub mod table;
