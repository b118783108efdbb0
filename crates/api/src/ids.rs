//! Typed contracts: one id type per kind of record, so that a job's id cannot stand where an
//! execution's is meant, and [`Token`], an API token that no log prints.

use std::fmt;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

macro_rules! id {
    ($($(#[$doc:meta])* $name:ident;)*) => {$(
        $(#[$doc])*
        #[derive(
            Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
            ToSchema,
        )]
        #[serde(transparent)]
        pub struct $name(pub i64);

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                self.0.fmt(f)
            }
        }

        impl From<i64> for $name {
            fn from(id: i64) -> Self {
                Self(id)
            }
        }

        impl From<$name> for i64 {
            fn from(id: $name) -> Self {
                id.0
            }
        }
    )*};
}

id! {
    /// An experiment's id.
    ExperimentId;
    /// A job's id.
    JobId;
    /// An execution's id (one attempt at a job).
    ExecutionId;
    /// An API token's id (not its secret).
    TokenId;
    /// A stored artifact's id (a checkpoint or a policy).
    ArtifactId;
}

/// An API token's secret. `Debug` and `Display` hide it, so that a configuration or a request
/// that holds one may be logged; [`Token::expose`] is the one way to read it.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(transparent)]
pub struct Token(String);

impl Token {
    /// A token with this secret.
    pub fn new(secret: impl Into<String>) -> Self {
        Self(secret.into())
    }

    /// The secret, for an `Authorization` header or for the person who asked for it.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl From<String> for Token {
    fn from(secret: String) -> Self {
        Self(secret)
    }
}

impl From<&str> for Token {
    fn from(secret: &str) -> Self {
        Self(secret.to_owned())
    }
}

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Token(***)")
    }
}

impl fmt::Display for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("***")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_prints_as_stars_and_travels_as_its_secret() {
        let token = Token::new("polab_secret");
        assert_eq!(format!("{token:?} {token}"), "Token(***) ***");
        assert_eq!(format!("{:?}", Some(token.clone())), "Some(Token(***))");
        assert_eq!(token.expose(), "polab_secret");
        let json = serde_json::to_string(&token).expect("json");
        assert_eq!(json, "\"polab_secret\"");
        assert_eq!(serde_json::from_str::<Token>(&json).expect("token"), token);
    }

    #[test]
    fn ids_travel_as_bare_integers() {
        assert_eq!(serde_json::to_string(&JobId(7)).expect("json"), "7");
        assert_eq!(
            serde_json::from_str::<ExecutionId>("12").expect("id"),
            ExecutionId(12)
        );
        assert_eq!(ExperimentId(3).to_string(), "3");
    }
}
