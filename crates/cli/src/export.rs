//! `polab export chart|table`: a paper's figures and tables from a server, by a script.

use std::path::{Path, PathBuf};

use anyhow::Context;
use polab_api::{Chart, Format, TableRequest};

use crate::platform::{ServerArgs, runtime};

/// What to export.
#[derive(Debug, clap::Subcommand)]
pub enum ExportCommand {
    /// A chart of a metric over filtered executions, seeds collapsed: SVG, a standalone
    /// pgfplots figure (tex) or CSV.
    Chart(ChartArgs),
    /// The summary table of filtered executions: a standalone booktabs table (tex), CSV or
    /// JSON.
    Table(TableArgs),
}

/// Which executions, grouped how, written where.
#[derive(Debug, clap::Args)]
pub struct Selection {
    #[command(flatten)]
    server: ServerArgs,
    /// Executions' filter as query pairs, as the web page's: `env=POCanon16-v0&tag=paper`,
    /// `param.agent.cost_limit=5` (repeatable).
    #[arg(long)]
    filter: Vec<String>,
    /// Comma-separated setting paths to group by; absent: every setting that varies but the
    /// seed; empty (`--group-by ''`): one group of everything.
    #[arg(long)]
    group_by: Option<String>,
    /// svg, tex, csv (or json for tables); from the output's extension when absent.
    #[arg(long)]
    format: Option<String>,
    /// The file to write; standard output when absent.
    #[arg(short, long)]
    output: Option<PathBuf>,
}

/// `polab export chart`.
#[derive(Debug, clap::Args)]
pub struct ChartArgs {
    #[command(flatten)]
    selection: Selection,
    /// The metric series, such as `test/return`.
    #[arg(long)]
    metric: String,
    /// x axis: step, index (the epoch), wall_time or episode.
    #[arg(long, default_value = "step")]
    x: String,
    /// The band: std, minmax or none.
    #[arg(long, default_value = "std")]
    band: String,
    /// Exponential moving average weight in [0, 1).
    #[arg(long, default_value_t = 0.0)]
    smooth: f64,
    /// Logarithmic x axis.
    #[arg(long)]
    log_x: bool,
    /// Logarithmic y axis.
    #[arg(long)]
    log_y: bool,
    /// The caption.
    #[arg(long)]
    title: Option<String>,
    /// Downsample to at most this many buckets of x.
    #[arg(long, default_value_t = polab_api::CHART_BUCKETS)]
    buckets: u64,
}

/// `polab export table`.
#[derive(Debug, clap::Args)]
pub struct TableArgs {
    #[command(flatten)]
    selection: Selection,
    /// The baseline group as `PATH=VALUE` (repeatable): the other groups' figures are given
    /// relative to it, in percent.
    #[arg(long)]
    baseline: Vec<String>,
}

impl Selection {
    /// The query pairs of the filter and grouping.
    fn pairs(&self) -> Vec<(String, String)> {
        let mut pairs: Vec<(String, String)> = Vec::new();
        for f in &self.filter {
            pairs.extend(form_urlencoded::parse(f.as_bytes()).into_owned());
        }
        if let Some(paths) = &self.group_by {
            pairs.push(("group_by".into(), paths.clone()));
        }
        pairs
    }

    /// The format asked for, or the one the output's extension names.
    fn format(&self, allowed: &[Format]) -> anyhow::Result<Format> {
        let name = match (&self.format, &self.output) {
            (Some(name), _) => name.clone(),
            (None, Some(path)) => path
                .extension()
                .and_then(|e| e.to_str())
                .context("give --format, or an output file ending in the format's name")?
                .to_owned(),
            (None, None) => allowed[0].as_str().to_owned(),
        };
        let format: Format = name.parse().map_err(anyhow::Error::msg)?;
        anyhow::ensure!(
            allowed.contains(&format),
            "this exports as {}, not {name}",
            allowed
                .iter()
                .map(|f| f.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
        Ok(format)
    }

    fn write(&self, text: &str) -> anyhow::Result<()> {
        match &self.output {
            Some(path) => write_file(path, text),
            None => {
                out!("{text}");
                Ok(())
            }
        }
    }
}

fn write_file(path: &Path, text: &str) -> anyhow::Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}

/// Runs `polab export`.
pub fn run(command: ExportCommand) -> anyhow::Result<()> {
    match command {
        ExportCommand::Chart(args) => {
            let s = &args.selection;
            let format = s.format(&[Format::Svg, Format::Tex, Format::Csv])?;
            let mut pairs = s.pairs();
            pairs.extend([
                ("metric".into(), args.metric.clone()),
                ("x".into(), args.x.clone()),
                ("band".into(), args.band.clone()),
                ("smooth".into(), args.smooth.to_string()),
                ("log_x".into(), args.log_x.to_string()),
                ("log_y".into(), args.log_y.to_string()),
                ("buckets".into(), args.buckets.to_string()),
            ]);
            if let Some(title) = &args.title {
                pairs.push(("title".into(), title.clone()));
            }
            let (chart, filter) = Chart::from_query(&pairs).map_err(anyhow::Error::msg)?;
            let text = runtime()?.block_on(s.server.client().chart(&filter, &chart, format))?;
            s.write(&text)
        }
        ExportCommand::Table(args) => {
            let s = &args.selection;
            let format = s.format(&[Format::Tex, Format::Csv, Format::Json])?;
            let mut pairs = s.pairs();
            for b in &args.baseline {
                let (path, value) = b
                    .split_once('=')
                    .with_context(|| format!("--baseline takes PATH=VALUE, not `{b}`"))?;
                pairs.push((format!("baseline.{path}"), value.to_owned()));
            }
            let (request, filter) = TableRequest::from_query(&pairs).map_err(anyhow::Error::msg)?;
            let client = s.server.client();
            let text = runtime()?.block_on(async {
                match format {
                    Format::Json => Ok(serde_json::to_string_pretty(
                        &client.table(&filter, &request).await?,
                    )? + "\n"),
                    _ => {
                        Ok::<_, anyhow::Error>(client.table_text(&filter, &request, format).await?)
                    }
                }
            })?;
            s.write(&text)
        }
    }
}
