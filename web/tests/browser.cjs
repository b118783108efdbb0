// The web page in a real browser, against a running server with data:
//   POLAB_URL=http://127.0.0.1:PORT POLAB_TOKEN=ADMIN_TOKEN NODE_PATH=.../node_modules \
//     node web/tests/browser.cjs
// It needs playwright-core (on NODE_PATH) and Chromium (POLAB_CHROMIUM, /usr/bin/chromium when
// unset). POLAB_TOKEN is an admin token: the script reads with it, signs the page in with it
// when the server protects reads, and acts as a worker with it for the live chart. Expected
// values come from the API, so any seed data of at least 3 executions in at least 2
// environments, with a `test/return` series and an experiment whose settings vary, will do. The
// script submits one experiment of one job itself (and finishes it). Exits 0 after printing
// what it checked, 1 on the first failure.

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
const TOKEN = process.env.POLAB_TOKEN || '';
const STEP_MS = 20_000;
// A guard against a hang, not a measure of speed: a loaded 2-core machine may start Chromium slowly.
const TOTAL_MS = 180_000;
// The series the result checks sort, filter, hover and chart by.
const METRIC = 'test/return';
// A token no server holds.
const WRONG_TOKEN = 'polab_not-a-token';

const checked = [];
const pageErrors = [];

function fail(message) {
  throw new Error(message);
}

function check(condition, message) {
  if (!condition) fail(message);
}

/** The API's answer to `path`, through Node's fetch, for the expectations: JSON, or the text of
 * answers of another type. `token` null sends none. */
async function call(method, path, { body, token = TOKEN, ok = true } = {}) {
  const headers = { 'Content-Type': 'application/json' };
  if (token) headers.Authorization = `Bearer ${token}`;
  const response = await fetch(BASE + path, {
    method,
    headers,
    body: body && JSON.stringify(body),
    signal: AbortSignal.timeout(STEP_MS),
  }).catch((e) => fail(`${method} ${BASE}${path}: ${e.cause?.message ?? e.message}`));
  const text = await response.text();
  if (ok) check(response.ok, `${method} ${path}: ${response.status} ${text}`);
  const json = (response.headers.get('content-type') || '').startsWith('application/json');
  return { status: response.status, body: json ? JSON.parse(text) : text };
}

const api = async (path) => (await call('GET', path)).body;
const post = async (path, body) => (await call('POST', path, { body })).body;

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
    (v) => v.querySelector(':scope > p.error:not([hidden])')?.textContent ?? null,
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

const hashQuery = async (page) =>
  new URLSearchParams((await page.evaluate(() => location.hash)).split('?')[1]);

function noPageErrors(step) {
  check(pageErrors.length === 0, `${step}: errors in the page:\n  ${pageErrors.join('\n  ')}`);
}

/** Waits until `probe()` (in Node) returns a truthy value, which it returns. */
async function until(what, probe) {
  const deadline = Date.now() + STEP_MS;
  for (;;) {
    const value = await probe();
    if (value) return value;
    if (Date.now() > deadline) fail(`${what}: not after ${STEP_MS} ms`);
    await new Promise((resolve) => setTimeout(resolve, 100));
  }
}

/** Whether a number shown with 4 significant digits (or as mean ± spread) reads `expected`. */
const shows = (text, expected) =>
  Math.abs(parseFloat(text) - expected) <= 5e-4 * Math.abs(expected) + 1e-9;

const chartPoints = (page, selector) =>
  page.$eval(selector, (f) => (f.dataset.points == null ? null : Number(f.dataset.points)));

async function main() {
  check(BASE, 'set POLAB_URL to the server, such as http://127.0.0.1:8080');
  check(TOKEN, 'set POLAB_TOKEN to an admin token ("polab token create --role admin")');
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
    const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
    page.setDefaultTimeout(STEP_MS);
    page.on('pageerror', (e) => pageErrors.push(`uncaught: ${e.message}`));
    page.on('console', (m) => {
      // A refused token is a 401 in the console: the sign-in check asks for it.
      if (m.type() === 'error' && !m.text().includes('401')) {
        pageErrors.push(`console: ${m.text()} (${m.location().url})`);
      }
    });

    // Sign-in: a server that protects reads makes the page ask for a token; a wrong one shows
    // the server's reason, the right one opens the page.
    const response = await page.goto(`${BASE}/`, { timeout: STEP_MS });
    check(response.ok(), `GET / answered ${response.status()}`);
    const anonymous = await call('GET', '/api/experiments', { token: null, ok: false });
    if (anonymous.status === 401) {
      await page.waitForSelector('#sign-in').catch(() => fail('the page asks for no token'));
      const refused = await call('GET', '/api/experiments', { token: WRONG_TOKEN, ok: false });
      check(refused.status === 401, `a wrong token reads: ${refused.status}`);
      await page.fill('#sign-in input[name=token]', WRONG_TOKEN);
      await page.click('#sign-in button[type=submit]');
      const shown = await page
        .waitForSelector('#sign-in .error:not([hidden])')
        .then((e) => e.textContent())
        .catch(() => fail('a wrong token shows no error'));
      check(
        shown === refused.body.error,
        `a wrong token shows "${shown}", the server says "${refused.body.error}"`,
      );
      await page.fill('#sign-in input[name=token]', TOKEN);
      await page.click('#sign-in button[type=submit]');
      checked.push(`the page asks for a token, shows "${shown}" for a wrong one`);
    } else {
      checked.push('reads are open (no --protect-reads): the page asks for no token');
    }
    await page
      .waitForSelector('#view[aria-busy="false"] table#experiments')
      .catch(() => fail('the experiments view did not load'));
    noPageErrors('sign-in');

    // The executions list: as many rows as the API gives for the same query.
    const all = await api('/api/executions?limit=50');
    check(
      all.items.length > 1,
      `the seed data needs at least 2 executions, /api/executions has ${all.items.length}`,
    );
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
    const inEnv = (e) => all.items.filter((x) => x.env === e).length;
    // The rarest env narrows the list; the commonest makes the most groups to compare.
    const env = envs.reduce((a, b) => (inEnv(b) < inEnv(a) ? b : a));
    const common = envs.reduce((a, b) => (inEnv(b) > inEnv(a) ? b : a));
    const narrowed = await api(`/api/executions?${new URLSearchParams({ env, limit: 50 })}`);
    check(narrowed.items.length < rows, `env=${env} does not narrow the list`);
    await page.fill('#filter input[name=env]', env);
    await loads(page, 'the filtered list', () => page.click('#filter button[type=submit]'));
    check((await hashQuery(page)).get('env') === env, `the filter's hash lacks env=${env}`);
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

    // Search by results: a result column, sorted by a click on its heading, best first, then
    // the other way; the order is the API's.
    await open(page, '#/executions');
    await page.selectOption('#columns select[name=series]', METRIC);
    await page.selectOption('#columns select[name=figure]', 'last');
    await loads(page, 'the list with a result column', () =>
      page.click('#columns button[type=submit]'),
    );
    check(
      (await hashQuery(page)).getAll('column').includes(METRIC),
      `adding a column of ${METRIC} puts no column=${METRIC} in the hash`,
    );
    for (const sort of [`-metric.${METRIC}`, `metric.${METRIC}`]) {
      await loads(page, `sorting by ${sort}`, () =>
        page.click(`#executions th[data-metric="${METRIC}"] a[title^="sort"]`),
      );
      check((await hashQuery(page)).get('sort') === sort, `the heading does not sort by ${sort}`);
      const expected = await api(
        `/api/executions?${new URLSearchParams({ column: METRIC, sort, limit: 50 })}`,
      );
      const shown = await page.$$eval('#executions tbody tr', (trs) =>
        trs.map((tr) => ({
          id: Number(tr.querySelector('td[data-col=id]').textContent),
          value: tr.querySelector('td[data-metric]').textContent,
        })),
      );
      const ids = expected.items.map((x) => x.id);
      check(
        JSON.stringify(shown.map((r) => r.id)) === JSON.stringify(ids),
        `sorted by ${sort}, the page shows ${shown.map((r) => r.id)}, the API ${ids}`,
      );
      expected.items.forEach((x, i) => {
        const value = x.metrics[METRIC];
        check(
          value == null ? shown[i].value === '—' : shows(shown[i].value, value),
          `execution ${x.id} shows ${METRIC} ${shown[i].value}, the API ${value}`,
        );
      });
    }
    noPageErrors('result column');
    checked.push(
      `a ${METRIC} column sorts the executions as the API's sort=-metric.${METRIC} and sort=metric.${METRIC}`,
    );

    // A filter by a result typed in the free text field reaches the API as it reads it.
    const results = (await api(`/api/executions?column=${METRIC}&limit=1000`)).items
      .map((x) => x.metrics[METRIC])
      .filter((v) => v != null)
      .sort((a, b) => a - b);
    check(results.length > 1, `the seed data needs 2 executions with ${METRIC}`);
    const threshold = results[Math.floor(results.length / 2)];
    const comparison = `metric.${METRIC}>${threshold}`;
    const above = await api(`/api/executions?${new URLSearchParams([[comparison, '']])}`);
    await page.fill('#filter input[name=params]', comparison);
    await loads(page, `the filter ${comparison}`, () => page.click('#filter button[type=submit]'));
    const total2 = await page.textContent('#total');
    check(
      total2.trim() === `${above.total} execution${above.total === 1 ? '' : 's'}`,
      `${comparison} shows "${total2}", the API has ${above.total}`,
    );
    check(
      (await page.inputValue('#filter input[name=params]')) === comparison,
      `the filter field does not read ${comparison} back`,
    );
    noPageErrors('result filter');
    checked.push(`the filter ${comparison} shows the API's ${above.total} executions`);

    // An execution's page: its series, its configuration and a chart of each of its main
    // metrics, as many points as the series holds (up to the chart's buckets).
    const vocabulary = await api('/api/vocabulary');
    const charted = (x) => x.series.filter((s) => vocabulary.overview.includes(s.name));
    let one;
    for (const x of narrowed.items.slice(0, 5)) {
      one = await api(`/api/executions/${x.id}`);
      if (charted(one).length > 0) break;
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
    const detail = await page.$$eval('.charts figure.chart', (fs) =>
      fs.map((f) => ({
        name: f.querySelector('figcaption').textContent,
        points: Number(f.dataset.points),
        canvas: f.querySelector('canvas') != null,
      })),
    );
    const expectedCharts = charted(one);
    check(
      detail.length === expectedCharts.length,
      `execution ${one.id} shows ${detail.length} charts, it holds ${expectedCharts.length} of ${vocabulary.overview}`,
    );
    for (const s of expectedCharts) {
      const chart = detail.find((c) => c.name === s.name);
      check(chart?.canvas, `execution ${one.id} draws no chart of ${s.name}`);
      check(
        s.points > 500 ? chart.points > 0 : chart.points === s.points,
        `the chart of ${s.name} draws ${chart.points} points of ${s.points}`,
      );
    }
    noPageErrors('execution');
    checked.push(
      `execution ${one.id} shows its ${series} series, its configuration and ${detail.length} charts`,
    );

    // Its policy and checkpoints: the API's artifacts in a table, or a line saying there are
    // none (seed data of recorded metrics has none).
    const held = await api(`/api/executions/${one.id}/artifacts`);
    const section = await page.$eval('#view', (v) => {
      const table = v.querySelector('table#artifacts');
      const empty = [...v.querySelectorAll('p.empty')].find(
        (p) => p.textContent === 'No checkpoint or policy yet.',
      );
      return {
        heading: [...v.querySelectorAll('h2')].some(
          (h) => h.textContent === 'Policy and checkpoints',
        ),
        empty: empty != null && !empty.hidden,
        table: table != null && !table.hidden,
        rows: table?.querySelectorAll('tbody tr').length ?? 0,
        policy: v.querySelector('p.downloads a[data-kind=policy]') != null,
      };
    });
    check(section.heading, `execution ${one.id} has no "Policy and checkpoints" section`);
    if (held.length === 0) {
      check(
        section.empty && !section.table && !section.policy,
        `execution ${one.id} has no artifacts but does not say "No checkpoint or policy yet.": ${JSON.stringify(section)}`,
      );
    } else {
      check(
        !section.empty && section.table && section.rows === held.length,
        `execution ${one.id} shows ${section.rows} artifacts, the API has ${held.length}`,
      );
      check(
        section.policy === held.some((a) => a.kind === 'policy'),
        `execution ${one.id}'s policy link does not follow its artifacts`,
      );
    }
    checked.push(
      held.length === 0
        ? `execution ${one.id}, with no artifacts, says "No checkpoint or policy yet."`
        : `execution ${one.id} lists the API's ${held.length} artifacts`,
    );

    // Compare: a chart of the filtered executions drawn from /api/aggregate; pointing at it
    // shows each group's value there in the legend.
    const filter = new URLSearchParams({ env: common });
    const metrics = await api(`/api/metrics?${filter}`);
    check(metrics.includes(METRIC), `/api/metrics?${filter} lacks ${METRIC}: ${metrics}`);
    const compare = new URLSearchParams({ env: common, metric: METRIC });
    await open(page, `#/compare?${compare}`);
    const groups = await api(`/api/aggregate?${compare}&buckets=500`);
    const points = groups.reduce((n, g) => n + g.x.length, 0);
    check(
      (await chartPoints(page, '#chart')) === points,
      `the compare chart draws ${await chartPoints(page, '#chart')} points, /api/aggregate has ${points}`,
    );
    const options = await page.$$eval('select[name=metric] option', (os) => os.map((o) => o.value));
    check(options.includes(METRIC), `the metric select lacks ${METRIC}: ${options}`);
    const plot = await page.$('#chart .u-over');
    const box = await plot.boundingBox();
    await page.mouse.move(box.x + box.width * 0.6, box.y + box.height / 2);
    // Away from the chart the legend shows each group's last value, under "last".
    const legend = await until('the legend follows the cursor', () =>
      page.$eval('#chart .legend', (l) =>
        l.querySelector('.at').textContent === 'last'
          ? null
          : [...l.querySelectorAll('.entry')].map((e) => ({
              label: e.querySelector('.label').textContent,
              x: e.querySelector('.value').dataset.x,
              value: e.querySelector('.value').textContent,
            })),
      ),
    );
    check(
      legend.length === groups.length,
      `the legend has ${legend.length} groups, /api/aggregate ${groups.length}`,
    );
    legend.forEach((entry, i) => {
      const k = groups[i].x.indexOf(Number(entry.x));
      check(k >= 0, `the legend of ${entry.label} points at x=${entry.x}, which it lacks`);
      check(
        shows(entry.value, groups[i].mean[k]),
        `at x=${entry.x}, ${entry.label} shows ${entry.value}, the API's mean is ${groups[i].mean[k]}`,
      );
    });
    // The wheel zooms in about the cursor; a shift-drag pans by as much as the mouse moved.
    const range = () => page.$eval('#chart', (f) => (f.dataset.range ?? '').split(',').map(Number));
    const [lo, hi] = await range();
    await page.mouse.wheel(0, -200);
    const [zlo, zhi] = await until('the wheel zooms in', async () => {
      const r = await range();
      return r[1] - r[0] < hi - lo ? r : null;
    });
    check(zlo >= lo && zhi <= hi, `zoomed into [${zlo}, ${zhi}], outside [${lo}, ${hi}]`);
    await page.keyboard.down('Shift');
    await page.mouse.down();
    await page.mouse.move(box.x + box.width * 0.4, box.y + box.height / 2, { steps: 4 });
    await page.mouse.up();
    await page.keyboard.up('Shift');
    const [plo, phi] = await range();
    check(
      plo > zlo && Math.abs(phi - plo - (zhi - zlo)) < 1e-6 * (zhi - zlo),
      `a shift-drag to the left pans [${zlo}, ${zhi}] right keeping its width: [${plo}, ${phi}]`,
    );
    noPageErrors('compare');
    checked.push(
      `#/compare draws /api/aggregate's ${points} points of ${METRIC} for env=${common}; at x=${legend[0].x} the legend shows ${legend.map((e) => e.value).join(', ')}; the wheel zooms [${lo}, ${hi}] to [${zlo.toFixed(0)}, ${zhi.toFixed(0)}] and a shift-drag pans it to [${plo.toFixed(0)}, ${phi.toFixed(0)}]`,
    );

    // Its SVG download is the server's SVG, fetched with the token and saved by the page.
    const href = await page.$eval('a[data-format=svg]', (a) => a.href);
    const svg = await call('GET', href.replace(BASE, ''));
    check(svg.body.includes('<svg'), `${href} holds no <svg`);
    const [download] = await Promise.all([
      page.waitForEvent('download'),
      page.click('a[data-format=svg]'),
    ]);
    const saved = await new Promise((resolve, reject) => {
      let text = '';
      download.createReadStream().then((s) => {
        s.on('data', (chunk) => {
          text += chunk;
        });
        s.on('end', () => resolve(text));
        s.on('error', reject);
      }, reject);
    });
    check(saved === svg.body, `the page saves another ${download.suggestedFilename()}`);
    noPageErrors('download');
    checked.push(`the SVG download ${href.replace(BASE, '')} saves the server's <svg>`);

    // Tables: the same rows and columns as /api/table's JSON; mean ± spread with one precision.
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
    const spreads = await page.$$eval('table#summary td', (tds) =>
      tds.map((td) => td.firstChild?.textContent ?? '').filter((t) => t.includes('±')),
    );
    for (const text of spreads) {
      const [mean, spread] = text.split(' ± ');
      const decimals = (s) => (s.split('.')[1] ?? '').length;
      check(
        decimals(mean) === decimals(spread),
        `"${text}": the mean and its spread have other precisions`,
      );
    }
    noPageErrors('tables');
    checked.push(
      `#/tables shows /api/table's ${tableRows} rows and ${expected.columns.length} columns, ${spreads.length} means ± spreads with one precision`,
    );

    // Parallel coordinates: a line per execution of an experiment whose settings vary, an
    // axis per varying setting and one for the figure.
    let grid;
    for (const x of await api('/api/experiments')) {
      const listed = await api(
        `/api/executions?${new URLSearchParams({ experiment: x.id, column: METRIC, limit: 1000 })}`,
      );
      const paths = [...new Set(listed.items.flatMap((e) => Object.keys(e.params)))].filter(
        (p) => new Set(listed.items.map((e) => JSON.stringify(e.params[p] ?? null))).size > 1,
      );
      if (paths.length) {
        grid = { experiment: x.id, items: listed.items, paths };
        break;
      }
    }
    check(grid, 'the seed data needs an experiment whose settings vary');
    await open(
      page,
      `#/grid?${new URLSearchParams({ experiment: grid.experiment, metric: METRIC })}`,
    );
    const lines = await page.$$eval('svg#parallel a.execution', (as) =>
      as.map((a) => Number(a.dataset.id)).sort((p, q) => p - q),
    );
    const gridIds = grid.items.map((x) => x.id).sort((p, q) => p - q);
    check(
      JSON.stringify(lines) === JSON.stringify(gridIds),
      `the grid of experiment ${grid.experiment} draws lines of ${lines}, it has ${gridIds}`,
    );
    const axes = await page.$$eval('svg#parallel g.axis .label', (ls) =>
      ls.map((l) => l.textContent),
    );
    check(
      JSON.stringify([...axes].sort()) === JSON.stringify([...grid.paths, METRIC].sort()),
      `the grid's axes are ${axes}, the varying settings ${grid.paths} and ${METRIC}`,
    );
    noPageErrors('grid');
    checked.push(
      `#/grid draws experiment ${grid.experiment}'s ${lines.length} executions on axes ${axes.join(', ')}`,
    );

    await liveChart(page, env);

    // Signing out forgets the token: a protected server asks for one again.
    if (anonymous.status === 401) {
      await page.click('#sign-out');
      await page.waitForSelector('#sign-in').catch(() => fail('signing out asks for no token'));
      checked.push('signing out forgets the token: the page asks for one again');
    }
  } finally {
    await browser.close();
  }
}

/** A live chart: the script submits a one-job experiment, claims it as a worker and uploads
 * batches of METRIC while the page shows its chart, which grows without a reload. */
async function liveChart(page, env) {
  const experiment = await post('/api/experiments', {
    name: 'browser-test live chart',
    seeds: [1],
    config: { env },
    // Before whatever else the queue holds, so that the claim below gets this job.
    priority: 1_000_000,
  });
  const { claim } = await post('/api/jobs/claim', { worker: 'browser-test', version: 'test' });
  check(claim, 'the claim of the live experiment got no job');
  let outcome = 'failed';
  try {
    const execution = await api(`/api/executions/${claim.execution_id}`);
    check(
      execution.experiment_id === experiment.id,
      `the claim got a job of experiment ${execution.experiment_id}, not ${experiment.id}`,
    );
    const batch = (seq) =>
      post(`/api/jobs/${claim.job_id}/batches`, {
        attempt: claim.attempt,
        seq,
        points: [0, 1].map((i) => {
          const idx = 2 * seq + i;
          return { name: METRIC, idx, step: 1000 * (idx + 1), wall_time: idx, value: 10 + idx };
        }),
        events: [],
      });
    await batch(0);
    await open(
      page,
      `#/compare?${new URLSearchParams({ experiment: experiment.id, metric: METRIC })}`,
    );
    await page.evaluate(() => {
      window.notReloaded = true;
    });
    const seen = [await chartPoints(page, '#chart')];
    for (const seq of [1, 2]) {
      // Workers report a while apart.
      await new Promise((resolve) => setTimeout(resolve, 1000));
      await batch(seq);
      const stored = (await api(`/api/executions/${claim.execution_id}`)).series.find(
        (s) => s.name === METRIC,
      ).points;
      seen.push(
        await until(`the live chart drawing batch ${seq} (${stored} points)`, async () =>
          (await chartPoints(page, '#chart')) === stored ? stored : null,
        ),
      );
    }
    check(
      await page.evaluate(() => window.notReloaded === true),
      'the page reloaded to show the new points',
    );
    outcome = 'succeeded';
    noPageErrors('live chart');
    checked.push(
      `the chart of running experiment ${experiment.id} grows as its worker reports: ${seen.join(', ')} points`,
    );
  } finally {
    await post(`/api/jobs/${claim.job_id}/finish`, { attempt: claim.attempt, outcome });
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
