//! API tokens: a secret made once and shown once, stored by its hash.

use polab_api::{ExecutionState, JobId, NewToken, Role, Token, TokenId};
use rand::RngCore;
use sha2::{Digest, Sha256};
use sqlx::Row;

use super::{Result, Store, now_ms, parse};

/// The hash a token is stored by. Tokens are 256 random bits, so a fast hash suffices: there is
/// no password to guess, and a slow hash would only slow every request.
pub fn hash_token(secret: &str) -> String {
    format!("{:x}", Sha256::digest(secret.as_bytes()))
}

/// The prefix of an attempt's token, which is looked up among the running attempts rather than
/// among the API tokens.
pub(crate) const ATTEMPT_PREFIX: &str = "polab_attempt_";

/// 256 random bits in hex after `prefix`.
pub(super) fn new_secret(prefix: &str) -> String {
    let mut bytes = [0u8; 32];
    rand::rng().fill_bytes(&mut bytes);
    std::iter::once(prefix.to_owned())
        .chain(bytes.iter().map(|b| format!("{b:02x}")))
        .collect()
}

/// Creates a token; its secret is in the answer and nowhere else.
pub async fn create_token(store: &Store, role: Role, name: &str) -> Result<NewToken> {
    let secret = new_secret("polab_");
    let id = store.create_token(&hash_token(&secret), role, name).await?;
    Ok(NewToken {
        id,
        role,
        token: Token::new(secret),
    })
}

impl Store {
    /// Stores a token by its hash.
    pub async fn create_token(&self, hash: &str, role: Role, name: &str) -> Result<TokenId> {
        Ok(sqlx::query(
            "INSERT INTO tokens (hash, role, name, created_at) VALUES ($1, $2, $3, $4) RETURNING id",
        )
        .bind(hash)
        .bind(role.as_str())
        .bind(name)
        .bind(now_ms())
        .fetch_one(&self.pool)
        .await?
        .try_get("id")
        .map(TokenId)?)
    }

    /// The job and attempt whose token has this hash, while that attempt runs.
    pub async fn token_attempt(&self, hash: &str) -> Result<Option<(JobId, u32)>> {
        sqlx::query("SELECT job_id, attempt FROM executions WHERE token_hash = $1 AND state = $2")
            .bind(hash)
            .bind(ExecutionState::Running.as_str())
            .fetch_optional(&self.pool)
            .await?
            .map(|row| {
                Ok((
                    JobId(row.try_get("job_id")?),
                    row.try_get::<i64, _>("attempt")? as u32,
                ))
            })
            .transpose()
    }

    /// The role of the token with this hash, if there is one.
    pub async fn token_role(&self, hash: &str) -> Result<Option<Role>> {
        sqlx::query("SELECT role FROM tokens WHERE hash = $1")
            .bind(hash)
            .fetch_optional(&self.pool)
            .await?
            .map(|row| parse(&row.try_get::<String, _>("role")?))
            .transpose()
    }
}
