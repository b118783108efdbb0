name: ci

on:
  push:
    branches: [main]
  pull_request:

permissions:
  contents: read

jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    services:
      postgres:
        image: postgres:15
        env:
          POSTGRES_PASSWORD: postgres
        ports:
          - 5432:5432
        options: >-
          --health-cmd "pg_isready -U postgres"
          --health-interval 5s
          --health-timeout 5s
          --health-retries 10
    env:
      CARGO_TERM_COLOR: always
      # The platform's tests make their databases on this server.
      POLAB_TEST_POSTGRES: postgres://postgres:postgres@localhost:5432/postgres
      # The browser test drives the runner's Chrome (Ubuntu's chromium package is a snap).
      POLAB_CHROMIUM: /usr/bin/google-chrome
    steps:
      - uses: actions/checkout@v4
      - uses: dtolnay/rust-toolchain@master
        with:
          toolchain: "1.95"
          components: rustfmt, clippy
      - uses: Swatinem/rust-cache@v2
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Validators of the deployment files, TeX Live for the LaTeX tests
        run: >-
          sudo apt-get update && sudo apt-get install -y --no-install-recommends docker-compose
          texlive-latex-base texlive-latex-recommended texlive-latex-extra texlive-pictures
      - name: fmt, clippy, deployment checks and the tests
        run: bash .ci/run
