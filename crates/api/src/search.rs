//! Executions searched by their results: a figure of one series (its last value, an extreme, a
//! mean), compared with a number, sorted by, or shown as a column.
//!
//! In a query a figure is a *spec*: `NAME` (the last value of series NAME), `max(NAME)`,
//! `min(NAME)`, `mean(NAME)` over the whole series, or `mean(NAME,K)` over its last K points. A
//! filter is the text `metric.SPEC OP NUMBER` with OP one of `<`, `<=`, `>`, `>=`, `=`, `!=`;
//! since `=` separates a query pair's key from its value, `metric.x>=5` arrives as the pair
//! (`metric.x>`, `5`) and `metric.x>5` as (`metric.x>5`, ``): [`MetricFilter::from_pair`] reads
//! the text back from either.

use std::fmt;

use crate::SORT_KEYS;

/// Which figure of a series.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Summary {
    /// The value of the point with the largest position.
    Last,
    /// The largest value.
    Max,
    /// The smallest value.
    Min,
    /// The mean of every value.
    Mean,
    /// The mean of the last K points.
    MeanOfLast(u32),
}

/// A figure of one series of an execution, such as `final/test/return` or `max(test/cost)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetricSpec {
    /// The series.
    pub name: String,
    /// Its figure.
    pub summary: Summary,
}

impl std::str::FromStr for MetricSpec {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let bad = |why: &str| format!("metric `{text}`: {why}");
        let call = ["max", "min", "mean"].into_iter().find_map(|f| {
            let args = text.strip_prefix(f)?.strip_prefix('(')?.strip_suffix(')')?;
            Some((f, args))
        });
        let (name, summary) = match call {
            None => (text, Summary::Last),
            Some(("max", args)) => (args, Summary::Max),
            Some(("min", args)) => (args, Summary::Min),
            Some((_, args)) => match args.rsplit_once(',') {
                None => (args, Summary::Mean),
                Some((name, k)) => {
                    let k = k
                        .parse::<u32>()
                        .ok()
                        .filter(|k| *k > 0)
                        .ok_or_else(|| bad("the count of `mean(NAME,K)` must be at least 1"))?;
                    (name, Summary::MeanOfLast(k))
                }
            },
        };
        if name.is_empty() {
            return Err(bad("no series named"));
        }
        Ok(Self {
            name: name.to_owned(),
            summary,
        })
    }
}

impl fmt::Display for MetricSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = &self.name;
        match self.summary {
            Summary::Last => write!(f, "{name}"),
            Summary::Max => write!(f, "max({name})"),
            Summary::Min => write!(f, "min({name})"),
            Summary::Mean => write!(f, "mean({name})"),
            Summary::MeanOfLast(k) => write!(f, "mean({name},{k})"),
        }
    }
}

/// How a figure compares with a number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Comparison {
    /// `<`
    Less,
    /// `<=`
    AtMost,
    /// `>`
    Greater,
    /// `>=`
    AtLeast,
    /// `=`
    Equal,
    /// `!=`
    NotEqual,
}

impl Comparison {
    /// Longest first, so that `<=` is not read as `<`.
    const ALL: [(&'static str, Self); 6] = [
        ("<=", Self::AtMost),
        (">=", Self::AtLeast),
        ("!=", Self::NotEqual),
        ("<", Self::Less),
        (">", Self::Greater),
        ("=", Self::Equal),
    ];

    /// The operator, as SQL and the query spell it alike.
    pub fn symbol(self) -> &'static str {
        match self {
            Self::Less => "<",
            Self::AtMost => "<=",
            Self::Greater => ">",
            Self::AtLeast => ">=",
            Self::Equal => "=",
            Self::NotEqual => "!=",
        }
    }
}

/// Only executions whose figure compares so with a number: `final/test/cost > 20`.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricFilter {
    /// The figure.
    pub spec: MetricSpec,
    /// The comparison.
    pub comparison: Comparison,
    /// The number (finite).
    pub value: f64,
}

/// The prefix of a metric filter's key and of a metric sort key.
pub const METRIC_PREFIX: &str = "metric.";

impl MetricFilter {
    /// Reads a query pair whose key starts with `metric.` (see the module's documentation).
    pub fn from_pair(key: &str, value: &str) -> Result<Self, String> {
        let text = if value.is_empty() && !key.ends_with(['<', '>', '!']) {
            key.to_owned()
        } else {
            format!("{key}={value}")
        };
        text.parse()
    }

    /// The filter as a query pair, split where the server reads it back.
    pub fn to_pair(&self) -> (String, String) {
        let text = self.to_string();
        match text.split_once('=') {
            Some((key, value)) => (key.to_owned(), value.to_owned()),
            None => (text, String::new()),
        }
    }
}

impl std::str::FromStr for MetricFilter {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let body = text
            .strip_prefix(METRIC_PREFIX)
            .ok_or_else(|| format!("metric filter `{text}` does not start with `metric.`"))?;
        // The operator is the last one in the text: a series name may hold `<` or `=` itself,
        // a number never does.
        let (at, symbol, comparison) = Comparison::ALL
            .iter()
            .filter_map(|&(symbol, c)| body.rfind(symbol).map(|at| (at, symbol, c)))
            .max_by_key(|&(at, symbol, _)| (at + symbol.len(), symbol.len()))
            .ok_or_else(|| {
                format!(
                    "metric filter `{text}` has no comparison: write `metric.SPEC OP NUMBER` with \
                     OP one of <, <=, >, >=, =, !="
                )
            })?;
        let number = &body[at + symbol.len()..];
        let value = number
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("metric filter `{text}`: `{number}` is not a finite number"))?;
        Ok(Self {
            spec: body[..at].trim().parse()?,
            comparison,
            value,
        })
    }
}

impl fmt::Display for MetricFilter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{METRIC_PREFIX}{}{}{}",
            self.spec,
            self.comparison.symbol(),
            self.value
        )
    }
}

/// What executions sort by: a column of theirs (one of [`SORT_KEYS`]) or a figure of their
/// results (`metric.SPEC`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SortKey {
    /// A column of the execution.
    Column(&'static str),
    /// A figure of a series; executions without it come last.
    Metric(MetricSpec),
}

impl SortKey {
    /// Reads a `sort` value: the key, and whether it is descending (`-` in front).
    pub fn parse(sort: &str) -> Result<(Self, bool), String> {
        let (key, descending) = match sort.strip_prefix('-') {
            Some(key) => (key, true),
            None => (sort, false),
        };
        if let Some(spec) = key.strip_prefix(METRIC_PREFIX) {
            return Ok((Self::Metric(spec.parse()?), descending));
        }
        match SORT_KEYS.iter().find(|k| **k == key) {
            Some(column) => Ok((Self::Column(column), descending)),
            None => Err(format!(
                "cannot sort by `{key}`: by one of {} or `metric.SPEC`, `-` in front for \
                 descending",
                SORT_KEYS.join(", ")
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(name: &str, summary: Summary) -> MetricSpec {
        MetricSpec {
            name: name.into(),
            summary,
        }
    }

    #[test]
    fn specs_read_back_as_written() {
        for (text, expected) in [
            (
                "final/test/return",
                spec("final/test/return", Summary::Last),
            ),
            ("max(test/cost)", spec("test/cost", Summary::Max)),
            ("min(a)", spec("a", Summary::Min)),
            ("mean(train/return)", spec("train/return", Summary::Mean)),
            (
                "mean(episode/return,10)",
                spec("episode/return", Summary::MeanOfLast(10)),
            ),
            // Not a call: a name of its own.
            ("maximum", spec("maximum", Summary::Last)),
        ] {
            let parsed: MetricSpec = text.parse().expect(text);
            assert_eq!(parsed, expected);
            assert_eq!(parsed.to_string(), text);
        }
        for bad in ["", "max()", "mean(x,0)", "mean(x,-1)", "mean(x,k)"] {
            assert!(bad.parse::<MetricSpec>().is_err(), "{bad}");
        }
    }

    #[test]
    fn filters_read_back_from_the_pairs_a_query_splits_them_into() {
        let cases = [
            (
                "metric.final/test/return>100",
                "",
                Comparison::Greater,
                100.0,
            ),
            (
                "metric.final/test/return>",
                "100",
                Comparison::AtLeast,
                100.0,
            ),
            ("metric.max(test/cost)<", "2.5", Comparison::AtMost, 2.5),
            ("metric.x<-3", "", Comparison::Less, -3.0),
            ("metric.x", "4", Comparison::Equal, 4.0),
            ("metric.x!", "4", Comparison::NotEqual, 4.0),
        ];
        for (key, value, comparison, number) in cases {
            let f = MetricFilter::from_pair(key, value).expect(key);
            assert_eq!((f.comparison, f.value), (comparison, number), "{key}");
            let (k, v) = f.to_pair();
            assert_eq!(MetricFilter::from_pair(&k, &v), Ok(f));
        }
        assert_eq!(
            MetricFilter::from_pair("metric.final/test/return>100", "")
                .map(|f| f.spec.name)
                .as_deref(),
            Ok("final/test/return")
        );
    }

    #[test]
    fn malformed_filters_name_what_is_wrong() {
        let err = |key: &str, value: &str| MetricFilter::from_pair(key, value).expect_err(key);
        assert!(err("metric.x", "").contains("no comparison"));
        assert!(err("metric.x>", "big").contains("`big` is not a finite number"));
        assert!(err("metric.x>", "inf").contains("not a finite number"));
        assert!(err("metric.>", "1").contains("no series named"));
        assert!(err("metric.mean(x,0)>", "1").contains("at least 1"));
    }

    #[test]
    fn sort_keys_are_columns_or_metrics() {
        assert_eq!(SortKey::parse("-seed"), Ok((SortKey::Column("seed"), true)));
        assert_eq!(
            SortKey::parse("-metric.max(test/return)"),
            Ok((SortKey::Metric(spec("test/return", Summary::Max)), true))
        );
        assert_eq!(
            SortKey::parse("metric.x"),
            Ok((SortKey::Metric(spec("x", Summary::Last)), false))
        );
        assert!(
            SortKey::parse("colour")
                .expect_err("not a key")
                .contains("cannot sort by `colour`")
        );
        assert!(
            SortKey::parse("metric.")
                .expect_err("no name")
                .contains("no series")
        );
    }
}
