//! A typed client of the REST API.

use std::time::Duration;

use reqwest::{RequestBuilder, StatusCode};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::{
    Aggregation, Artifact, ArtifactId, ArtifactKind, ArtifactUpload, Batch, BatchResponse, Chart,
    ClaimRequest, ClaimResponse, ErrorBody, Execution, ExecutionDetail, ExecutionFilter,
    ExecutionId, Experiment, ExperimentId, ExperimentSpec, Finish, Format, GroupSeries, Health,
    Heartbeat, HeartbeatResponse, Job, JobId, NewToken, Page, PolicyQuery, RunEvent, RunRequest,
    RunStarted, Series, SummaryTable, TableRequest, Token, TokenRequest,
};

/// Why a call failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The server could not be reached, or the connection broke: worth retrying.
    #[error("cannot reach the server: {0}")]
    Unreachable(#[source] reqwest::Error),
    /// The server answered with an error status.
    #[error("{status}: {message}")]
    Status {
        /// The status.
        status: StatusCode,
        /// The server's error message.
        message: String,
    },
    /// The answer could not be read.
    #[error("unexpected answer: {0}")]
    Decode(#[source] reqwest::Error),
    /// A download could not be written where it was going.
    #[error("writing the download: {0}")]
    Write(#[source] std::io::Error),
}

impl ClientError {
    /// Whether trying again later may succeed (network trouble, or the server failing or
    /// restarting), rather than the request being refused.
    pub fn is_transient(&self) -> bool {
        match self {
            Self::Unreachable(_) => true,
            Self::Status { status, .. } => {
                status.is_server_error() || *status == StatusCode::TOO_MANY_REQUESTS
            }
            Self::Decode(_) | Self::Write(_) => false,
        }
    }

    /// The status, if the server answered.
    pub fn status(&self) -> Option<StatusCode> {
        match self {
            Self::Status { status, .. } => Some(*status),
            _ => None,
        }
    }
}

/// How long an artifact's upload or download may take: long enough for a replay buffer of a
/// million steps over a slow link.
const ARTIFACT_TIMEOUT: Duration = Duration::from_secs(3600);

/// A client of one server, with an optional API token.
#[derive(Debug, Clone)]
pub struct Client {
    http: reqwest::Client,
    base: String,
    token: Option<Token>,
}

impl Client {
    /// A client of the server at `base` (such as `http://127.0.0.1:8080`).
    pub fn new(base: &str, token: Option<Token>) -> Self {
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(60))
            .connect_timeout(Duration::from_secs(5))
            .build()
            .unwrap_or_default();
        Self {
            http,
            base: base.trim_end_matches('/').to_owned(),
            token,
        }
    }

    /// The server's address.
    pub fn base(&self) -> &str {
        &self.base
    }

    fn request(&self, method: reqwest::Method, path: &str) -> RequestBuilder {
        let builder = self.http.request(method, format!("{}{path}", self.base));
        match &self.token {
            Some(token) => builder.bearer_auth(token.expose()),
            None => builder,
        }
    }

    /// The answer if it is a success, else the server's error.
    async fn answer(builder: RequestBuilder) -> Result<reqwest::Response, ClientError> {
        let response = builder.send().await.map_err(ClientError::Unreachable)?;
        let status = response.status();
        if status.is_success() {
            return Ok(response);
        }
        let text = response.text().await.map_err(ClientError::Unreachable)?;
        let message = serde_json::from_str::<ErrorBody>(&text).map_or(text, |body| body.error);
        Err(ClientError::Status { status, message })
    }

    async fn send<T: DeserializeOwned>(builder: RequestBuilder) -> Result<T, ClientError> {
        Self::answer(builder)
            .await?
            .json()
            .await
            .map_err(ClientError::Decode)
    }

    /// A rendered answer (SVG, LaTeX, CSV) as text.
    async fn text(&self, path: &str, query: &[(String, String)]) -> Result<String, ClientError> {
        Self::answer(self.request(reqwest::Method::GET, path).query(query))
            .await?
            .text()
            .await
            .map_err(ClientError::Decode)
    }

    async fn get<T: DeserializeOwned>(&self, path: &str) -> Result<T, ClientError> {
        Self::send(self.request(reqwest::Method::GET, path)).await
    }

    async fn post<T: DeserializeOwned>(
        &self,
        path: &str,
        body: &impl Serialize,
    ) -> Result<T, ClientError> {
        Self::send(self.request(reqwest::Method::POST, path).json(body)).await
    }

    /// `GET /api/health`.
    pub async fn health(&self) -> Result<Health, ClientError> {
        self.get("/api/health").await
    }

    /// `POST /api/experiments`: submits an experiment.
    pub async fn submit(&self, spec: &ExperimentSpec) -> Result<Experiment, ClientError> {
        self.post("/api/experiments", spec).await
    }

    /// `GET /api/experiments`.
    pub async fn experiments(&self) -> Result<Vec<Experiment>, ClientError> {
        self.get("/api/experiments").await
    }

    /// `GET /api/experiments/{id}`.
    pub async fn experiment(&self, id: ExperimentId) -> Result<Experiment, ClientError> {
        self.get(&format!("/api/experiments/{id}")).await
    }

    /// `GET /api/experiments/{id}/jobs`.
    pub async fn jobs(&self, experiment: ExperimentId) -> Result<Vec<Job>, ClientError> {
        self.get(&format!("/api/experiments/{experiment}/jobs"))
            .await
    }

    /// `POST /api/experiments/{id}/cancel`.
    pub async fn cancel(&self, id: ExperimentId) -> Result<Experiment, ClientError> {
        self.post(&format!("/api/experiments/{id}/cancel"), &())
            .await
    }

    /// `POST /api/jobs/claim`: leases the next job this worker may run.
    pub async fn claim(&self, request: &ClaimRequest) -> Result<ClaimResponse, ClientError> {
        self.post("/api/jobs/claim", request).await
    }

    /// `POST /api/jobs/{id}/heartbeat`: renews the lease.
    pub async fn heartbeat(
        &self,
        job: JobId,
        beat: &Heartbeat,
    ) -> Result<HeartbeatResponse, ClientError> {
        self.post(&format!("/api/jobs/{job}/heartbeat"), beat).await
    }

    /// `POST /api/jobs/{id}/batches`: uploads metrics.
    pub async fn upload(&self, job: JobId, batch: &Batch) -> Result<BatchResponse, ClientError> {
        self.post(&format!("/api/jobs/{job}/batches"), batch).await
    }

    /// `POST /api/jobs/{id}/finish`: ends the attempt.
    pub async fn finish(&self, job: JobId, finish: &Finish) -> Result<Job, ClientError> {
        self.post(&format!("/api/jobs/{job}/finish"), finish).await
    }

    /// `POST /api/runs`: starts a run outside the queue, leased to this caller.
    pub async fn start_run(&self, request: &RunRequest) -> Result<RunStarted, ClientError> {
        self.post("/api/runs", request).await
    }

    /// The same client with another token (a run's, say).
    pub fn with_token(&self, token: Token) -> Self {
        Self {
            token: Some(token),
            ..self.clone()
        }
    }

    /// `GET /api/executions`, filtered, sorted and paged.
    pub async fn executions(
        &self,
        filter: &ExecutionFilter,
    ) -> Result<Page<Execution>, ClientError> {
        Self::send(
            self.request(reqwest::Method::GET, "/api/executions")
                .query(&filter.to_query()),
        )
        .await
    }

    /// `GET /api/aggregate`: a metric over the filtered executions, per group and x.
    pub async fn aggregate(
        &self,
        filter: &ExecutionFilter,
        aggregation: &Aggregation,
    ) -> Result<Vec<GroupSeries>, ClientError> {
        let mut query = filter.to_query();
        query.extend(aggregation.to_query());
        Self::send(
            self.request(reqwest::Method::GET, "/api/aggregate")
                .query(&query),
        )
        .await
    }

    /// `GET /api/chart`: a chart of the filtered executions, rendered as `format` (SVG, a
    /// pgfplots figure or CSV).
    pub async fn chart(
        &self,
        filter: &ExecutionFilter,
        chart: &Chart,
        format: Format,
    ) -> Result<String, ClientError> {
        let mut query = filter.to_query();
        query.extend(chart.to_query());
        query.push(("format".into(), format.as_str().into()));
        self.text("/api/chart", &query).await
    }

    /// `GET /api/table`: the summary table of the filtered executions.
    pub async fn table(
        &self,
        filter: &ExecutionFilter,
        request: &TableRequest,
    ) -> Result<SummaryTable, ClientError> {
        let mut query = filter.to_query();
        query.extend(request.to_query());
        Self::send(
            self.request(reqwest::Method::GET, "/api/table")
                .query(&query),
        )
        .await
    }

    /// `GET /api/table` rendered as `format` (a booktabs table or CSV).
    pub async fn table_text(
        &self,
        filter: &ExecutionFilter,
        request: &TableRequest,
        format: Format,
    ) -> Result<String, ClientError> {
        let mut query = filter.to_query();
        query.extend(request.to_query());
        query.push(("format".into(), format.as_str().into()));
        self.text("/api/table", &query).await
    }

    /// `GET /api/metrics`: the metric names the filtered executions hold.
    pub async fn metrics(&self, filter: &ExecutionFilter) -> Result<Vec<String>, ClientError> {
        Self::send(
            self.request(reqwest::Method::GET, "/api/metrics")
                .query(&filter.to_query()),
        )
        .await
    }

    /// `GET /api/executions/{id}`.
    pub async fn execution(&self, id: ExecutionId) -> Result<ExecutionDetail, ClientError> {
        self.get(&format!("/api/executions/{id}")).await
    }

    /// `GET /api/executions/{id}/series?name=...`: one metric series in full.
    pub async fn series(&self, execution: ExecutionId, name: &str) -> Result<Series, ClientError> {
        Self::send(
            self.request(
                reqwest::Method::GET,
                &format!("/api/executions/{execution}/series"),
            )
            .query(&[("name", name)]),
        )
        .await
    }

    /// `GET /api/executions/{id}/events`.
    pub async fn events(&self, execution: ExecutionId) -> Result<Vec<RunEvent>, ClientError> {
        self.get(&format!("/api/executions/{execution}/events"))
            .await
    }

    /// `POST /api/tokens`: a new API token (admin only).
    pub async fn create_token(&self, request: &TokenRequest) -> Result<NewToken, ClientError> {
        self.post("/api/tokens", request).await
    }

    /// `POST /api/jobs/{id}/artifacts`: streams `body` in as an artifact of `upload`'s attempt.
    pub async fn upload_artifact(
        &self,
        job: JobId,
        upload: &ArtifactUpload,
        body: reqwest::Body,
    ) -> Result<Artifact, ClientError> {
        Self::send(
            self.request(reqwest::Method::POST, &format!("/api/jobs/{job}/artifacts"))
                .query(upload)
                .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
                .timeout(ARTIFACT_TIMEOUT)
                .body(body),
        )
        .await
    }

    /// `GET /api/jobs/{id}/artifacts`: a job's artifacts (of `kind`, or all), newest first.
    pub async fn job_artifacts(
        &self,
        job: JobId,
        kind: Option<ArtifactKind>,
    ) -> Result<Vec<Artifact>, ClientError> {
        let query: Vec<(&str, &str)> = kind.iter().map(|k| ("kind", k.as_str())).collect();
        Self::send(
            self.request(reqwest::Method::GET, &format!("/api/jobs/{job}/artifacts"))
                .query(&query),
        )
        .await
    }

    /// `GET /api/executions/{id}/artifacts`.
    pub async fn execution_artifacts(
        &self,
        execution: ExecutionId,
    ) -> Result<Vec<Artifact>, ClientError> {
        self.get(&format!("/api/executions/{execution}/artifacts"))
            .await
    }

    /// `GET /api/artifacts/{id}`, written into `out` as it arrives; answers the bytes written.
    pub async fn download_artifact(
        &self,
        id: ArtifactId,
        out: &mut impl std::io::Write,
    ) -> Result<u64, ClientError> {
        self.download(
            self.request(reqwest::Method::GET, &format!("/api/artifacts/{id}")),
            out,
        )
        .await
    }

    /// `GET /api/executions/{id}/policy`: the execution's latest policy, or the one at `step`,
    /// written into `out`.
    pub async fn download_policy(
        &self,
        execution: ExecutionId,
        step: Option<u64>,
        out: &mut impl std::io::Write,
    ) -> Result<u64, ClientError> {
        let request = self
            .request(
                reqwest::Method::GET,
                &format!("/api/executions/{execution}/policy"),
            )
            .query(&PolicyQuery { step });
        self.download(request, out).await
    }

    /// Downloads `url` (a whole address, with this client's token) into `out`.
    pub async fn download_url(
        &self,
        url: &str,
        out: &mut impl std::io::Write,
    ) -> Result<u64, ClientError> {
        let request = self.http.get(url);
        let request = match &self.token {
            Some(token) => request.bearer_auth(token.expose()),
            None => request,
        };
        self.download(request, out).await
    }

    async fn download(
        &self,
        request: RequestBuilder,
        out: &mut impl std::io::Write,
    ) -> Result<u64, ClientError> {
        let mut response = Self::answer(request.timeout(ARTIFACT_TIMEOUT)).await?;
        let mut written = 0;
        while let Some(chunk) = response.chunk().await.map_err(ClientError::Unreachable)? {
            out.write_all(&chunk).map_err(ClientError::Write)?;
            written += chunk.len() as u64;
        }
        out.flush().map_err(ClientError::Write)?;
        Ok(written)
    }

    /// `DELETE /api/experiments/{id}` (admin only): the experiment and all it holds.
    pub async fn delete_experiment(&self, id: ExperimentId) -> Result<(), ClientError> {
        Self::answer(self.request(reqwest::Method::DELETE, &format!("/api/experiments/{id}")))
            .await
            .map(drop)
    }
}
