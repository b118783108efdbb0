//! SQL built piece by piece for either database: the dialects side by side, bound values,
//! multi-row INSERTs.

use polab_api::{ExecutionId, ExperimentId, JobId};
use sqlx::Any;
use sqlx::any::AnyArguments;
use sqlx::query::Query;

use super::Result;

/// Which database a store runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dialect {
    /// PostgreSQL: the shared store for many machines.
    Postgres,
    /// SQLite: the embedded default.
    Sqlite,
}

impl Dialect {
    /// The name of the database.
    pub fn name(self) -> &'static str {
        match self {
            Self::Postgres => "postgres",
            Self::Sqlite => "sqlite",
        }
    }

    /// The placeholder of the `n`th value (from 1) in a built statement. SQLite reads `$N`
    /// too, but finds each numbered or named value by a linear scan, which makes a multi-row
    /// INSERT quadratic in its values; its anonymous `?` is bound in order at no cost.
    fn placeholder(self, n: usize) -> String {
        match self {
            Self::Postgres => format!("${n}"),
            Self::Sqlite => "?".to_owned(),
        }
    }

    /// The largest multiple of `width` at or below `x` (x >= 0): PostgreSQL rounds a cast to an
    /// integer, SQLite truncates it.
    pub(super) fn bucket(self, x: &str, width: &str) -> String {
        match self {
            Self::Postgres => format!("FLOOR({x} / {width}) * {width}"),
            Self::Sqlite => format!("CAST({x} / {width} AS BIGINT) * {width}"),
        }
    }

    /// The row lock of a claim: PostgreSQL's claimers skip each other's rows; SQLite's single
    /// connection runs one claim at a time.
    pub(super) fn claim_lock(self) -> &'static str {
        match self {
            Self::Postgres => "FOR UPDATE SKIP LOCKED",
            Self::Sqlite => "",
        }
    }
}

/// Rows per multi-row INSERT: under both databases' limits on bound values.
const ROWS_PER_INSERT: usize = 1000;

/// A value bound to a numbered placeholder.
#[derive(Debug, Clone)]
pub(super) enum Arg {
    Int(i64),
    Real(f64),
    Text(String),
    NoText,
}

impl From<i64> for Arg {
    fn from(v: i64) -> Self {
        Self::Int(v)
    }
}
/// Ids bind as the integers the store keeps them as.
macro_rules! id_arg {
    ($($id:ty),*) => {$(
        impl From<$id> for Arg {
            fn from(id: $id) -> Self {
                Self::Int(id.0)
            }
        }
    )*};
}

id_arg!(ExperimentId, JobId, ExecutionId);

impl From<f64> for Arg {
    fn from(v: f64) -> Self {
        Self::Real(v)
    }
}
impl From<&str> for Arg {
    fn from(v: &str) -> Self {
        Self::Text(v.to_owned())
    }
}
impl From<String> for Arg {
    fn from(v: String) -> Self {
        Self::Text(v)
    }
}
impl From<Option<String>> for Arg {
    fn from(v: Option<String>) -> Self {
        v.map_or(Self::NoText, Self::Text)
    }
}

/// A statement built piece by piece, with each database's placeholders (sqlx's own builder
/// writes `?` for `Any`, which PostgreSQL refuses).
#[derive(Debug)]
pub(super) struct Sql {
    dialect: Dialect,
    text: String,
    args: Vec<Arg>,
}

impl Sql {
    pub(super) fn new(dialect: Dialect, text: &str) -> Self {
        Self {
            dialect,
            text: text.to_owned(),
            args: Vec::new(),
        }
    }

    pub(super) fn push(&mut self, text: &str) -> &mut Self {
        self.text.push_str(text);
        self
    }

    pub(super) fn bind(&mut self, arg: impl Into<Arg>) -> &mut Self {
        self.args.push(arg.into());
        self.text
            .push_str(&self.dialect.placeholder(self.args.len()));
        self
    }

    /// `(v1, v2, ...)` of one row.
    pub(super) fn row(&mut self, args: impl IntoIterator<Item = Arg>) -> &mut Self {
        self.push("(");
        for (k, arg) in args.into_iter().enumerate() {
            if k > 0 {
                self.push(", ");
            }
            self.bind(arg);
        }
        self.push(")")
    }

    pub(super) fn query(&self) -> Query<'_, Any, AnyArguments<'_>> {
        self.args
            .iter()
            .fold(sqlx::query(&self.text), |q, arg| match arg {
                Arg::Int(v) => q.bind(*v),
                Arg::Real(v) => q.bind(*v),
                Arg::Text(v) => q.bind(v.as_str()),
                Arg::NoText => q.bind(None::<String>),
            })
    }
}

/// Multi-row INSERTs of `rows` under `head` (`INSERT INTO t (a, b) VALUES `), `tail` after each;
/// the rows stored.
pub(super) async fn insert_rows(
    dialect: Dialect,
    conn: &mut sqlx::AnyConnection,
    head: &str,
    tail: &str,
    rows: Vec<Vec<Arg>>,
) -> Result<u64> {
    let mut stored = 0;
    let mut rows = rows.into_iter().peekable();
    while rows.peek().is_some() {
        let mut sql = Sql::new(dialect, head);
        for (k, row) in rows.by_ref().take(ROWS_PER_INSERT).enumerate() {
            if k > 0 {
                sql.push(", ");
            }
            sql.row(row);
        }
        sql.push(tail);
        stored += sql.query().execute(&mut *conn).await?.rows_affected();
    }
    Ok(stored)
}
