//! API tokens: a secret made once and shown once, stored by its hash.

use polab_api::{NewToken, Role, Token, TokenId};
use rand::RngCore;
use sha2::{Digest, Sha256};
use sqlx::Row;

use super::{Result, Store, now_ms, parse};

/// The hash a token is stored by. Tokens are 256 random bits, so a fast hash suffices: there is
/// no password to guess, and a slow hash would only slow every request.
pub fn hash_token(secret: &str) -> String {
    Sha256::digest(secret.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Creates a token; its secret is in the answer and nowhere else.
pub async fn create_token(store: &Store, role: Role, name: &str) -> Result<NewToken> {
    let mut bytes = [0u8; 32];
    rand::rng().fill_bytes(&mut bytes);
    let secret: String = std::iter::once("polab_".to_owned())
        .chain(bytes.iter().map(|b| format!("{b:02x}")))
        .collect();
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
