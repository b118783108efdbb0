// Validates KEDA's objects (ScaledObject, TriggerAuthentication) in YAML files against KEDA's
// own CRD schemas, as packaged by kubernetes-models (npm: @kubernetes-models/keda), which the
// core API's validators do not know. Used by scripts/lint-deploy.
//   node scripts/check_keda.mjs FILE...
import { readFileSync } from 'node:fs';
import { createRequire } from 'node:module';
import { join, resolve } from 'node:path';
import { pathToFileURL } from 'node:url';

// The packages live in target/lintnode, not beside this script.
const modules = resolve(process.env.LINT_NODE_DIR ?? 'target/lintnode', 'node_modules');
const require = createRequire(join(modules, 'index.js'));
const yaml = require('js-yaml');
const kedaModule = join(modules, '@kubernetes-models/keda/keda.sh/v1alpha1/index.js');
const keda = await import(pathToFileURL(kedaModule).href);

let failed = false;
for (const file of process.argv.slice(2)) {
  for (const doc of yaml.loadAll(readFileSync(file, 'utf8')).filter(Boolean)) {
    const Kind = keda[doc.kind];
    try {
      if (!Kind || doc.apiVersion !== 'keda.sh/v1alpha1') {
        throw new Error(`not a KEDA object: ${doc.apiVersion} ${doc.kind}`);
      }
      new Kind(doc).validate();
    } catch (e) {
      failed = true;
      console.error(`${file}: ${doc.kind} ${doc.metadata?.name}: ${e.message}`);
    }
  }
}
process.exit(failed ? 1 : 0);
