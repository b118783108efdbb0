// The web page in a real browser, against a running server with data:
//   POLAB_URL=http://127.0.0.1:PORT NODE_PATH=.../node_modules node web/tests/browser.cjs
// It needs playwright-core (on NODE_PATH) and Chromium (POLAB_CHROMIUM, /usr/bin/chromium when
// unset). Expected counts come from the API, so any seed data of at least 3 executions in at
// least 2 environments will do. Exits 0 after printing what it checked, 1 on the first failure.

const { chromium } = (() => {
  try {
    return require('playwright-core');
  } catch {
    console.error(
      'FAIL: no playwright-core: run `npm install --prefix DIR playwright-core@1` and set NODE_PATH=DIR/node_modules',
    );
    process.exit(1);
  }
})();

const BASE = (process.env.POLAB_URL || '').replace(/\/$/, '');
const STEP_MS = 20_000;
const TOTAL_MS = 60_000;

const checked = [];
const pageErrors = [];

function fail(message) {
  throw new Error(message);
}

function check(condition, message) {
  if (!condition) fail(message);
}

/** JSON from the API, through Node's fetch, for the expectations. */
async function api(path) {
  const response = await fetch(BASE + path, { signal: AbortSignal.timeout(STEP_MS) }).catch((e) =>
    fail(`GET ${BASE}${path}: ${e.cause?.message ?? e.message}`),
  );
  const text = await response.text();
  check(response.ok, `GET ${path}: ${response.status} ${text}`);
  return JSON.parse(text);
}

/** Does `action`, which shows another view, and waits until that view has loaded. The page
 * marks #view aria-busy=false once a view has loaded: clearing the mark first tells the new
 * view from the old one. */
async function loads(page, what, action) {
  await page.$eval('#view', (v) => v.removeAttribute('aria-busy'));
  await action();
  await page
    .waitForSelector('#view[aria-busy="false"]', { timeout: STEP_MS })
    .catch(() => fail(`${what} did not finish loading`));
  const error = await page.$eval(
    '#view',
    (v) => v.querySelector(':scope > p.error')?.textContent ?? null,
  );
  check(error == null, `${what} shows an error: ${error}`);
}

/** Shows `hash` and waits for its view. */
const open = (page, hash) =>
  loads(page, hash, () =>
    page.evaluate((h) => {
      location.hash = h;
    }, hash),
  );

const rowCount = (page, table) => page.$$eval(`table#${table} tbody tr`, (rows) => rows.length);

function noPageErrors(step) {
  check(pageErrors.length === 0, `${step}: errors in the page:\n  ${pageErrors.join('\n  ')}`);
}

async function main() {
  check(BASE, 'set POLAB_URL to the server, such as http://127.0.0.1:8080');
  const browser = await chromium.launch({
    executablePath: process.env.POLAB_CHROMIUM || '/usr/bin/chromium',
    args: [
      '--headless',
      '--no-sandbox',
      '--disable-gpu',
      '--disable-quic',
      '--no-first-run',
      '--disable-background-networking',
      '--disable-component-update',
      '--disable-sync',
    ],
    timeout: STEP_MS,
  });
  try {
    const page = await browser.newPage();
    page.setDefaultTimeout(STEP_MS);
    page.on('pageerror', (e) => pageErrors.push(`uncaught: ${e.message}`));
    page.on('console', (m) => {
      if (m.type() === 'error') pageErrors.push(`console: ${m.text()} (${m.location().url})`);
    });

    // The executions list: as many rows as the API gives for the same query.
    const all = await api('/api/executions?limit=50');
    check(
      all.items.length > 1,
      `the seed data needs at least 2 executions, /api/executions has ${all.items.length}`,
    );
    const response = await page.goto(`${BASE}/`, { timeout: STEP_MS });
    check(response.ok(), `GET / answered ${response.status()}`);
    await page
      .waitForSelector('#view[aria-busy="false"] table#experiments', { timeout: STEP_MS })
      .catch(() => fail('the experiments view did not load'));
    await open(page, '#/executions');
    const rows = await rowCount(page, 'executions');
    check(
      rows === all.items.length,
      `#/executions shows ${rows} rows, the API has ${all.items.length}`,
    );
    const total = await page.textContent('#total');
    check(
      total.trim() === `${all.total} executions`,
      `the count reads "${total}", expected "${all.total} executions"`,
    );
    noPageErrors('executions');
    checked.push(`the executions table shows the API's ${rows} rows and "${total}"`);

    // Filtering by an env that not every execution has narrows it to that env's executions.
    const envs = [...new Set(all.items.map((x) => x.env))];
    check(
      envs.length > 1,
      `the seed data needs executions in 2 envs, the first page has only ${envs}`,
    );
    const env = envs[envs.length - 1];
    const narrowed = await api(`/api/executions?${new URLSearchParams({ env, limit: 50 })}`);
    check(narrowed.items.length < rows, `env=${env} does not narrow the list`);
    await page.fill('#filter input[name=env]', env);
    await loads(page, 'the filtered list', () => page.click('#filter button[type=submit]'));
    const hash = await page.evaluate(() => location.hash);
    check(
      new URLSearchParams(hash.split('?')[1]).get('env') === env,
      `the filter's hash is ${hash}`,
    );
    const shownEnvs = await page.$$eval('table#executions tbody td[data-col=env]', (tds) =>
      tds.map((td) => td.textContent),
    );
    check(
      shownEnvs.length === narrowed.items.length,
      `env=${env} shows ${shownEnvs.length} rows, the API has ${narrowed.items.length}`,
    );
    check(
      shownEnvs.every((e) => e === env),
      `env=${env} shows rows of other envs: ${shownEnvs}`,
    );
    noPageErrors('filter');
    checked.push(
      `the env filter ${env} narrows the table to the API's ${shownEnvs.length} rows of that env`,
    );

    // An execution's page: its series, its configuration and a chart (one image) of each of
    // its main metrics. The first of this env's executions with such a metric, if any has one.
    const CHARTED = ['test/return', 'test/cost', 'train/return', 'train/cost', 'alpha', 'sigma'];
    const charted = (x) => x.series.filter((s) => CHARTED.includes(s.name)).length;
    let one;
    for (const x of narrowed.items.slice(0, 5)) {
      one = await api(`/api/executions/${x.id}`);
      if (charted(one) > 0) break;
    }
    await open(page, `#/executions/${one.id}`);
    const series = await rowCount(page, 'series');
    check(
      series === one.series.length,
      `execution ${one.id} lists ${series} series, the API has ${one.series.length}`,
    );
    const config = JSON.parse(await page.textContent('pre.config'));
    check(
      JSON.stringify(config) === JSON.stringify(one.config),
      `execution ${one.id} shows another configuration`,
    );
    const detailCharts = await waitForImages(page, '.charts img', `execution ${one.id}'s charts`);
    check(
      detailCharts === charted(one),
      `execution ${one.id} shows ${detailCharts} charts, it holds ${charted(one)} of ${CHARTED}`,
    );
    noPageErrors('execution');
    checked.push(
      `execution ${one.id} shows its ${series} series, its configuration and ${detailCharts} charts`,
    );

    // Compare: one chart of a metric the filtered executions hold.
    const filter = new URLSearchParams({ env });
    const metrics = await api(`/api/metrics?${filter}`);
    check(Array.isArray(metrics) && metrics.length > 0, `/api/metrics?${filter} lists no metric`);
    const metric = metrics.includes('test/return') ? 'test/return' : metrics[0];
    await open(page, `#/compare?${new URLSearchParams({ env, metric })}`);
    check(
      (await waitForImages(page, 'img#chart', 'the compare chart')) === 1,
      'the compare view has no img#chart',
    );
    const options = await page.$$eval('select[name=metric] option', (os) => os.map((o) => o.value));
    check(options.includes(metric), `the metric select lacks ${metric}: ${options}`);
    noPageErrors('compare');
    checked.push(`#/compare shows the chart of ${metric} for env=${env}`);

    // Its SVG download is the server's SVG.
    const href = await page.$eval('a[data-format=svg]', (a) => a.href);
    const svg = await fetch(href, { signal: AbortSignal.timeout(STEP_MS) });
    const body = await svg.text();
    check(svg.status === 200, `${href}: ${svg.status} ${body}`);
    check(
      (svg.headers.get('content-type') || '').startsWith('image/svg+xml'),
      `${href} is ${svg.headers.get('content-type')}, not image/svg+xml`,
    );
    check(body.includes('<svg'), `${href} holds no <svg`);
    checked.push(
      `the SVG download ${href.replace(BASE, '')} answers 200 image/svg+xml with an <svg>`,
    );

    // Tables: the same rows and columns as /api/table's JSON.
    const expected = await api(`/api/table?${filter}`);
    await open(page, `#/tables?${filter}`);
    const tableRows = await rowCount(page, 'summary');
    check(
      tableRows === expected.rows.length,
      `#/tables shows ${tableRows} rows, /api/table has ${expected.rows.length}`,
    );
    const heads = await page.$$eval('table#summary thead th', (ths) =>
      ths.map((th) => th.textContent),
    );
    for (const c of expected.columns)
      check(heads.includes(c.label), `#/tables lacks the column ${c.label}: ${heads}`);
    noPageErrors('tables');
    checked.push(
      `#/tables shows /api/table's ${tableRows} rows and ${expected.columns.length} columns`,
    );
  } finally {
    await browser.close();
  }
}

/** Waits until every image matching `selector` has loaded; fails with the page's message if
 * one breaks. Returns how many there are. */
async function waitForImages(page, selector, what) {
  const state = () =>
    page.$$eval(selector, (imgs) =>
      imgs.map((img) => ({
        src: img.src,
        done: img.complete,
        width: img.naturalWidth,
        error: img.closest('figure')?.querySelector('.error:not([hidden])')?.textContent ?? null,
      })),
    );
  const deadline = Date.now() + STEP_MS;
  for (;;) {
    const imgs = await state();
    const broken = imgs.find((i) => i.done && i.width === 0);
    if (broken) {
      // The page fetches the reason after the image fails: give it a moment to show it.
      await page.waitForTimeout(500);
      const again = (await state()).find((i) => i.src === broken.src);
      fail(`${what}: ${broken.src} did not load: ${again?.error ?? 'no message'}`);
    }
    if (imgs.every((i) => i.done)) return imgs.length;
    if (Date.now() > deadline) fail(`${what}: images still loading after ${STEP_MS} ms`);
    await page.waitForTimeout(100);
  }
}

const timer = setTimeout(() => {
  console.error(`FAIL: the browser test took over ${TOTAL_MS / 1000} s`);
  process.exit(1);
}, TOTAL_MS);

main().then(
  () => {
    clearTimeout(timer);
    for (const line of checked) console.log(`ok: ${line}`);
    process.exit(0);
  },
  (e) => {
    clearTimeout(timer);
    for (const line of checked) console.log(`ok: ${line}`);
    console.error(`FAIL: ${e.message}`);
    process.exit(1);
  },
);
