// Lints GitHub workflow files with actionlint (the npm package `actionlint`, its WebAssembly
// build: the Go binary cannot be fetched here). Usage: node scripts/actionlint.cjs FILE...
// Exits 1 when it finds anything.
const fs = require("fs");
const path = require("path");
const { createLinter } = require(path.resolve(process.env.ACTIONLINT_DIR, "node_modules/actionlint"));

(async () => {
  const lint = await createLinter();
  let findings = 0;
  for (const file of process.argv.slice(2)) {
    for (const r of lint(fs.readFileSync(file, "utf8"), file)) {
      console.log(`${r.file}:${r.line}:${r.column}: ${r.message} [${r.kind}]`);
      findings += 1;
    }
  }
  process.exit(findings > 0 ? 1 : 0);
})();
