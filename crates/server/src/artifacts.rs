//! The artifact store: where checkpoints and policies live, named by a URL. A local directory
//! (a path or `file://`) by default; `s3://BUCKET/PREFIX` (AWS and S3-compatible servers such as
//! MinIO, Ceph or R2), `gs://BUCKET/PREFIX`, `az://CONTAINER/PREFIX` and `memory://` through
//! Apache Arrow's `object_store`, the one crate that speaks all of them with streaming multipart
//! uploads. Cloud stores take their settings from the server's environment, as `object_store`
//! names them (`AWS_ACCESS_KEY_ID`, `AWS_ENDPOINT`, `AWS_ALLOW_HTTP`, `GOOGLE_SERVICE_ACCOUNT`,
//! `AZURE_STORAGE_ACCOUNT_NAME`, ...).
//!
//! Bodies stream through: an upload is written in parts as it arrives, hashed on the way, and
//! only exists in the store once whole (a local store renames it into place; a cloud store
//! completes its multipart upload), so a server killed mid-upload leaves no partial object.

use std::path::Path as FsPath;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use futures_util::stream::{BoxStream, Stream, StreamExt};
use object_store::local::LocalFileSystem;
use object_store::path::Path;
use object_store::prefix::PrefixStore;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload, WriteMultipart};
use sha2::{Digest, Sha256};

/// Why the artifact store failed.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactsError {
    /// The URL names no store this server can open.
    #[error("artifact store {url}: {reason}")]
    Config {
        /// The URL as given.
        url: String,
        /// Why it cannot be opened.
        reason: String,
    },
    /// The store refused or failed an operation.
    #[error("artifact store: {0}")]
    Store(#[from] object_store::Error),
    /// The body being uploaded broke off.
    #[error("the upload broke off: {0}")]
    Body(String),
}

/// How long the check at opening may take: the store's client retries a server it cannot
/// reach for minutes, which would hide a wrong endpoint behind a server that seems to hang.
const PROBE_TIMEOUT: Duration = Duration::from_secs(10);

/// Parts of a multipart upload in flight at once.
const CONCURRENT_PARTS: usize = 4;

/// An open artifact store.
#[derive(Debug, Clone)]
pub struct Artifacts {
    store: Arc<dyn ObjectStore>,
    url: String,
}

/// What an upload stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stored {
    /// Bytes written.
    pub size: u64,
    /// Their SHA-256, hex.
    pub sha256: String,
}

impl Artifacts {
    /// Opens the store at `url`, configured from the environment, and checks that it can write,
    /// read and delete there: a misconfigured or unreachable store is an error now, not at the
    /// first upload.
    pub async fn open(url: &str) -> Result<Self, ArtifactsError> {
        Self::open_with(url, std::env::vars()).await
    }

    /// As [`Artifacts::open`], configured by `options` (`object_store`'s keys, such as
    /// `aws_endpoint`) instead of the environment.
    pub async fn open_with(
        url: &str,
        options: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, ArtifactsError> {
        let config = |reason: String| ArtifactsError::Config {
            url: url.to_owned(),
            reason,
        };
        let store: Arc<dyn ObjectStore> = match url::Url::parse(url) {
            Ok(parsed) if parsed.scheme() != "file" && parsed.scheme().len() > 1 => {
                let (store, prefix) = object_store::parse_url_opts(&parsed, options)
                    .map_err(|e| config(e.to_string()))?;
                if prefix.as_ref().is_empty() {
                    Arc::from(store)
                } else {
                    Arc::new(PrefixStore::new(store, prefix))
                }
            }
            // A path, or a file:// URL: a directory, made if missing.
            parsed => {
                let dir = match parsed {
                    Ok(u) => u
                        .to_file_path()
                        .map_err(|()| config("not a local path".into()))?,
                    Err(_) => FsPath::new(url).to_path_buf(),
                };
                std::fs::create_dir_all(&dir).map_err(|e| config(e.to_string()))?;
                Arc::new(LocalFileSystem::new_with_prefix(&dir).map_err(|e| config(e.to_string()))?)
            }
        };
        let artifacts = Self {
            store,
            url: url.to_owned(),
        };
        match tokio::time::timeout(PROBE_TIMEOUT, artifacts.probe()).await {
            Ok(Ok(())) => Ok(artifacts),
            Ok(Err(e)) => Err(config(e.to_string())),
            Err(_) => Err(config(format!(
                "no answer within {} s (is it reachable, and its endpoint right?)",
                PROBE_TIMEOUT.as_secs()
            ))),
        }
    }

    /// The default store beside a database: a directory `artifacts` next to a SQLite file,
    /// memory for a database in memory, and under the user's data directory otherwise.
    pub fn default_url(database_url: &str) -> String {
        if database_url.starts_with("sqlite::memory:") || database_url.contains("mode=memory") {
            return "memory://".into();
        }
        let file = database_url
            .strip_prefix("sqlite://")
            .map(|rest| rest.split('?').next().unwrap_or(rest));
        let dir = match file.and_then(|f| FsPath::new(f).parent()) {
            Some(parent) => parent.to_path_buf(),
            None => dirs::data_dir()
                .unwrap_or_else(std::env::temp_dir)
                .join("polab"),
        };
        dir.join("artifacts").display().to_string()
    }

    /// The URL it was opened with.
    pub fn url(&self) -> &str {
        &self.url
    }

    async fn probe(&self) -> Result<(), object_store::Error> {
        // A key of its own: servers starting together on one store must not delete each
        // other's probe.
        let key = Path::from(format!(".polab/probe-{:016x}", rand::random::<u64>()));
        self.store
            .put(&key, PutPayload::from_static(b"polab"))
            .await?;
        self.store.get(&key).await?.bytes().await?;
        self.store.delete(&key).await
    }

    /// Stores `body` at `key`, streamed in parts, and says how long it was and its hash. A body
    /// that breaks off leaves nothing behind.
    pub async fn put<E: std::fmt::Display>(
        &self,
        key: &str,
        body: impl Stream<Item = Result<Bytes, E>>,
    ) -> Result<Stored, ArtifactsError> {
        let upload = self.store.put_multipart(&Path::from(key)).await?;
        let mut writer = WriteMultipart::new(upload);
        let mut hash = Sha256::new();
        let mut size = 0u64;
        let mut body = std::pin::pin!(body);
        while let Some(chunk) = body.next().await {
            let chunk = match chunk {
                Ok(chunk) => chunk,
                Err(e) => {
                    let _ = writer.abort().await;
                    return Err(ArtifactsError::Body(e.to_string()));
                }
            };
            if let Err(e) = writer.wait_for_capacity(CONCURRENT_PARTS).await {
                let _ = writer.abort().await;
                return Err(e.into());
            }
            hash.update(&chunk);
            size += chunk.len() as u64;
            writer.put(chunk);
        }
        writer.finish().await?;
        Ok(Stored {
            size,
            sha256: format!("{:x}", hash.finalize()),
        })
    }

    /// The bytes at `key`, as a stream.
    pub async fn get(
        &self,
        key: &str,
    ) -> Result<BoxStream<'static, Result<Bytes, object_store::Error>>, ArtifactsError> {
        Ok(self.store.get(&Path::from(key)).await?.into_stream())
    }

    /// Removes the object at `key`; one already gone is no error.
    pub async fn delete(&self, key: &str) -> Result<(), ArtifactsError> {
        match self.store.delete(&Path::from(key)).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }

    /// Removes every object under `prefix`.
    pub async fn delete_prefix(&self, prefix: &str) -> Result<(), ArtifactsError> {
        let listed = self
            .store
            .list(Some(&Path::from(prefix)))
            .map(|meta| meta.map(|m| m.location))
            .boxed();
        let mut deleted = self.store.delete_stream(listed);
        while let Some(result) = deleted.next().await {
            match result {
                Ok(_) | Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }
}
