// polab's web page: hash-routed views over the REST API under /api. No build step and no
// framework. Every element is made with createElement (createElementNS in SVG) and every text
// goes in as a text node, so nothing the API returns is ever parsed as HTML. Charts are drawn by
// uPlot (web/vendor/, loaded by index.html as the global `uPlot`).

const PAGE_SIZE = 50;
// The most executions one request lists (the API's MAX_PAGE).
const MAX_PAGE = 1000;
// Buckets of x per group that a chart asks for: as many as the server's SVG charts draw.
const CHART_BUCKETS = 500;
// A view refetches at most once per REFRESH_MS, however many changes the stream reports.
const REFRESH_MS = 1000;
// Waits before reconnecting a dropped stream, longer after each failure in a row.
const RECONNECT_MS = [1000, 2000, 5000, 10_000, 30_000];
// The server sends a keep-alive every 15 s: a stream silent for this long has dropped without
// its connection telling (a laptop asleep, a network switched), and is opened again.
const STREAM_SILENCE_MS = 40_000;
// The stream outlives the last view that followed it by this much, so that the next view reuses
// it instead of reconnecting.
const STREAM_LINGER_MS = 5000;
// Where the API token lives: sessionStorage keeps it for this tab's session only.
const TOKEN_KEY = 'polab.token';
// The server's words (GET /api/vocabulary, loaded before the first view): job and execution
// states, the keys executions sort by, and the metrics an execution's page charts first.
let JOB_STATES;
let EXECUTION_STATES;
let SORT_COLUMNS;
let DETAIL_METRICS;
// The filter keys with a field of their own in the executions form; any other key (param.PATH,
// metric filters, id) goes in its free text field.
const FILTER_FIELDS = ['experiment', 'env', 'encoder', 'state', 'tag'];
// The executions list's own keys: the rest of its query is the executions filter.
const LIST_KEYS = ['sort', 'limit', 'offset', 'column'];
// The chart's own keys: the rest of a compare query is the executions filter.
const CHART_KEYS = ['metric', 'x', 'group_by', 'band', 'smooth', 'log_x', 'log_y', 'format'];
// The chart keys that only say how the page draws: /api/aggregate takes the others.
const STYLE_KEYS = ['band', 'smooth', 'log_x', 'log_y', 'format'];
// Settings shown in columns of their own (or not at all), left out of the settings column.
const OWN_COLUMN_PATHS = ['seed', 'env', 'agent.encoder.kind'];
// The setting that names a variant: legends show its value alone, as the server's do.
const VARIANT_PATH = 'variant';
const X_LABELS = {
  step: 'environment steps',
  index: 'epoch',
  wall_time: 'wall time (s)',
  episode: 'episode',
};
// Colours of a chart's groups, in order.
const PALETTE = [
  '#2459c4',
  '#d1495b',
  '#2a9d8f',
  '#e39a2d',
  '#7b4fb5',
  '#5d8a2f',
  '#c2588e',
  '#4a4e69',
  '#8d6e3f',
  '#1b98c4',
];
// Parallel coordinates colour an execution's line from its figure, low to high (plasma, without
// its palest end, which vanishes on white).
const FIGURE_COLOURS = ['#0d0887', '#6a00a8', '#b12a90', '#e16462', '#fca636'];
const NO_FIGURE_COLOUR = '#b8bfcc';
// The series a result column or grid starts with, the first that the executions hold.
const PREFERRED_RESULTS = ['final/test/return', 'test/return'];
// The figures of a series a metric spec can name, as the API spells them (`mean_last`:
// `mean(NAME,K)`).
const FIGURES = [
  ['last', 'last value'],
  ['max', 'max'],
  ['min', 'min'],
  ['mean', 'mean'],
  ['mean_last', 'mean of the last K'],
];

// ---- DOM and formatting helpers

/** `node` with attributes (`on...` are listeners, `true` a bare attribute) and children. */
function build(node, attrs, children) {
  for (const [key, value] of Object.entries(attrs)) {
    if (value == null || value === false) continue;
    if (key.startsWith('on')) node.addEventListener(key.slice(2), value);
    else if (key === 'dataset') Object.assign(node.dataset, value);
    else node.setAttribute(key, value === true ? '' : String(value));
  }
  // Strings become text nodes: append never parses them.
  node.append(
    ...children
      .flat(Infinity)
      .filter((c) => c != null && c !== false)
      .map((c) => (c instanceof Node ? c : String(c))),
  );
  return node;
}

/** An HTML element with attributes and children. */
const el = (tag, attrs = {}, ...children) => build(document.createElement(tag), attrs, children);

const SVG_NS = 'http://www.w3.org/2000/svg';

/** An SVG element with attributes and children. */
const svgEl = (tag, attrs = {}, ...children) =>
  build(document.createElementNS(SVG_NS, tag), attrs, children);

const pad = (n) => String(n).padStart(2, '0');

function time(ms) {
  if (ms == null) return '';
  const d = new Date(ms);
  return (
    `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ` +
    `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`
  );
}

function duration(ms) {
  const s = ms / 1000;
  if (s < 60) return `${s.toFixed(1)} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
  return `${(s / 3600).toFixed(1)} h`;
}

const numberFormat = new Intl.NumberFormat('en', {
  maximumSignificantDigits: 4,
  useGrouping: false,
});
const num = (x) => (x == null ? '—' : numberFormat.format(x));
// Axis ticks: short (2.5K, 1.2M), so that they stay legible on small charts.
const tickFormat = new Intl.NumberFormat('en', {
  notation: 'compact',
  maximumSignificantDigits: 3,
});
const percentFormat = new Intl.NumberFormat('en', {
  maximumFractionDigits: 1,
  signDisplay: 'exceptZero',
});
const plural = (n, word) => `${n} ${word}${n === 1 ? '' : 's'}`;

/** `x` rounded to `decimals` decimals (a negative count rounds to tens, hundreds, ...). */
function fixed(x, decimals) {
  const unit = 10 ** -decimals;
  // Rounding first turns -0.001 into -0, which prints as 0.
  const rounded = Math.round(x / unit) * unit;
  return rounded.toFixed(Math.max(decimals, 0));
}

/** A mean and its spread with one precision (contract section 5): the spread to 2 significant
 * digits, the mean to as many decimals; a spread of 0 or none: the mean to 4 significant digits. */
function meanSpread(mean, spread) {
  if (!spread) return num(mean);
  let decimals = 1 - Math.floor(Math.log10(Math.abs(spread)));
  // Rounding may carry into a third digit (0.0996 to 0.100): then one decimal fewer.
  if (Math.abs(Number(fixed(spread, decimals))) >= 10 ** (2 - decimals)) decimals -= 1;
  return `${fixed(mean, decimals)} ± ${fixed(spread, decimals)}`;
}

/** A setting's value as the filters take it: JSON, strings bare. */
const settingValue = (v) => (typeof v === 'string' ? v : JSON.stringify(v));

/** A setting's value for people: as the filters take it, but an unset one (null: the thesis's
 * unconstrained) as `none`. */
const settingText = (v) => (v === null ? 'none' : settingValue(v));

/** How a group is named in legends, as the server names it: `path=value` pairs, a variant by its
 * name alone, `none` for null; a single group of everything by `whole`. */
function groupLabel(key, whole) {
  const entries = Object.entries(key);
  if (!entries.length) return whole;
  return entries
    .map(([path, v]) =>
      path === VARIANT_PATH && typeof v === 'string' ? v : `${path}=${settingText(v)}`,
    )
    .join(', ');
}

/** `#/PATH?QUERY`, without the `?` when the query is empty. */
function hashFor(path, query) {
  const q = new URLSearchParams(query).toString();
  return q ? `#/${path}?${q}` : `#/${path}`;
}

/** Shows `path` with `query`, again when that is already shown (a submit should refresh). */
function go(path, query) {
  const hash = hashFor(path, query);
  if (hash === location.hash) route();
  else location.hash = hash;
}

// A comparison of a result: `metric.SPEC>NUMBER` needs no `=`; with one (`metric.x>=5`) the `=`
// splits it into a pair like any other, as the API reads it.
const isComparison = (key) => /[<>]/.test(key);

/** Free text of `KEY=VALUE` pairs and `metric.SPEC>NUMBER` comparisons, separated by spaces or
 * `&`, as query pairs. */
function parsePairs(text) {
  const decode = (s) => {
    try {
      return decodeURIComponent(s);
    } catch {
      return s;
    }
  };
  const pairs = [];
  for (const token of text.split(/[\s&]+/)) {
    if (!token) continue;
    const at = token.indexOf('=');
    if (at < 0 && isComparison(token)) {
      pairs.push([decode(token), '']);
      continue;
    }
    if (at <= 0) {
      throw new Error(`\`${token}\` is not of the form KEY=VALUE or metric.NAME>NUMBER`);
    }
    pairs.push([decode(token.slice(0, at)), decode(token.slice(at + 1))]);
  }
  return pairs;
}

const formatPairs = (pairs, separator) =>
  pairs.map(([k, v]) => (v === '' && isComparison(k) ? k : `${k}=${v}`)).join(separator);

/** Whether a change of the stream concerns the executions that `filter` selects, as far as the
 * change tells: by its experiment and its execution. */
function concerns(filter, change) {
  const experiment = filter.get('experiment');
  const id = filter.get('id');
  return (
    (experiment == null || Number(experiment) === change.experiment) &&
    (id == null || Number(id) === change.execution)
  );
}

const pause = (ms, signal) =>
  new Promise((resolve) => {
    const timer = setTimeout(resolve, ms);
    signal.addEventListener('abort', () => {
      clearTimeout(timer);
      resolve();
    });
  });

// ---- API

/** `text` as JSON, or undefined when it is none. */
function parseJson(text) {
  try {
    return JSON.parse(text);
  } catch {
    return undefined;
  }
}

/** The server wants a token (a 401): the page asks for one. `refused`: it had one, and the
 * server does not take it. */
class SignInNeeded extends Error {
  constructor(message, refused) {
    super(message);
    this.refused = refused;
  }
}

const storedToken = () => sessionStorage.getItem(TOKEN_KEY);

/** fetch of the API with the session's token, if any. A 401 throws SignInNeeded with the
 * server's words. */
async function authorised(path, { signal, headers = {} } = {}) {
  const token = storedToken();
  const response = await fetch(path, {
    signal,
    headers: token ? { ...headers, Authorization: `Bearer ${token}` } : headers,
  });
  if (response.status === 401) {
    const text = await response.text();
    throw new SignInNeeded(parseJson(text)?.error ?? (text || 'a token is needed'), token != null);
  }
  return response;
}

/** A size in bytes, as the largest unit it has at least one of. */
function bytes(n) {
  const units = ['B', 'KiB', 'MiB', 'GiB', 'TiB'];
  let i = 0;
  while (n >= 1024 && i < units.length - 1) {
    n /= 1024;
    i += 1;
  }
  return `${i === 0 ? n : n.toFixed(1)} ${units[i]}`;
}

/** The server's `error` text of a failed answer. */
async function failure(path, response) {
  const text = await response.text();
  return parseJson(text)?.error ?? `${path}: ${response.status} ${response.statusText}`;
}

/** GETs JSON from the API; a failure throws the server's `error` text. */
async function api(path, signal) {
  const response = await authorised(path, { signal, headers: { Accept: 'application/json' } });
  if (!response.ok) throw new Error(await failure(path, response));
  const body = parseJson(await response.text());
  if (body === undefined) throw new Error(`${path} did not answer JSON`);
  return body;
}

/** A click on a download link: fetches its file with the token (a plain link could not send
 * it) and saves it from an object URL; a failure shows in `problem`. */
function tokenDownload(problem, what) {
  return async (event) => {
    event.preventDefault();
    const link = event.currentTarget;
    problem.hidden = true;
    try {
      const response = await authorised(link.href);
      if (!response.ok) throw new Error(await failure(link.href, response));
      const url = URL.createObjectURL(await response.blob());
      el('a', { href: url, download: link.getAttribute('download') }).click();
      // The browser reads the blob after the click returns: let it go a while later.
      setTimeout(() => URL.revokeObjectURL(url), 10_000);
    } catch (e) {
      if (e instanceof SignInNeeded) signIn(e);
      else showProblem(problem, `No ${what(link)}: ${e.message}`);
    }
  };
}

/** Download links for `base?query&format=F`, marked `data-format=F`. */
function downloads(base, query, name, formats) {
  const problem = el('span', { class: 'error', role: 'alert', hidden: true });
  const save = tokenDownload(problem, (link) => link.dataset.format);
  return el(
    'p',
    { class: 'downloads' },
    'Download: ',
    formats.map((format) => {
      const q = new URLSearchParams(query);
      q.set('format', format);
      return el(
        'a',
        {
          href: `${base}?${q}`,
          download: `${name}.${format}`,
          dataset: { format },
          onclick: save,
        },
        format.toUpperCase(),
      );
    }),
    problem,
  );
}

const problemLine = () => el('p', { class: 'error', role: 'alert', hidden: true });

function showProblem(line, message) {
  line.textContent = message;
  line.hidden = false;
}

const field = (label, input, attrs = {}) => el('label', attrs, el('span', {}, label), input);

/** <option>s of `[value, label]` pairs, `chosen` selected. */
const options = (values, chosen) =>
  values.map(([value, label]) => el('option', { value, selected: value === chosen }, label));

const select = (name, values, chosen) => el('select', { name }, options(values, chosen));

/** Fills `metricSelect` with the metric names of the executions that `filter` (query pairs)
 * selects, keeping its choice, else `chosen`, else the first of `preferred` they hold. */
async function listMetrics(metricSelect, filter, chosen, preferred, signal) {
  const names = await api(`/api/metrics?${new URLSearchParams(filter)}`, signal);
  const pick = metricSelect.value || chosen || preferred.find((name) => names.includes(name)) || '';
  const choices = [...new Set([...names, pick].filter(Boolean))].sort();
  metricSelect.replaceChildren(...options([['', '—'], ...choices.map((n) => [n, n])], pick));
}

/** A metric spec's parts (contract section 1: `NAME`, `max(NAME)`, `min(NAME)`, `mean(NAME)`,
 * `mean(NAME,K)`): its figure (one of FIGURES), its series and K. */
function parseSpec(spec) {
  const [, figure, series, k] = spec.match(/^(max|min|mean)\((.+?)(?:,(\d+))?\)$/) ?? [
    null,
    'last',
    spec,
    null,
  ];
  return { figure: k == null ? figure : 'mean_last', series, k };
}

/** The fields that make a metric spec, starting from the spec `chosen`. */
function specPicker(chosen) {
  const { figure, series: name, k } = parseSpec(chosen);
  const names = select('series', [['', 'loading…']], '');
  const figures = select('figure', FIGURES, figure);
  const count = el('input', {
    name: 'k',
    type: 'number',
    min: 1,
    value: k ?? 10,
    disabled: figures.value !== 'mean_last',
    title: 'how many of the last points',
  });
  figures.addEventListener('change', () => {
    count.disabled = figures.value !== 'mean_last';
  });
  return {
    inputs: [field('Metric', names), field('Figure', figures), field('K', count)],
    /** The series select, for listMetrics, and the series of `chosen`. */
    select: names,
    series: name,
    /** The spec chosen, or '' when no series is. */
    spec() {
      const series = names.value;
      if (!series) return '';
      if (figures.value === 'last') return series;
      if (figures.value === 'mean_last') return `mean(${series},${Math.max(1, count.value)})`;
      return `${figures.value}(${series})`;
    },
  };
}

// ---- Sign-in: servers that protect reads answer 401 without a token (contract section 3).

/** Shows the sign-in form in place of the view; a refused token is forgotten and the server's
 * reason shown. */
function signIn(why) {
  leaving?.abort();
  closeStream();
  const root = document.getElementById('view');
  if (why.refused) sessionStorage.removeItem(TOKEN_KEY);
  showSignOut();
  // Several reads of a view may be refused at once: one form answers them all.
  if (root.querySelector('#sign-in') && !why.refused) return;
  const problem = problemLine();
  const token = el('input', {
    name: 'token',
    type: 'password',
    required: true,
    autocomplete: 'off',
    placeholder: 'polab_…',
  });
  const form = el(
    'form',
    { class: 'filter', id: 'sign-in' },
    field('API token', token, { class: 'wide' }),
    el('div', { class: 'buttons' }, el('button', { type: 'submit' }, 'Sign in')),
    problem,
  );
  form.addEventListener('submit', (event) => {
    event.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, token.value.trim());
    start();
  });
  if (why.refused) showProblem(problem, why.message);
  root.replaceChildren(
    el('h1', {}, 'Sign in'),
    el(
      'p',
      { class: 'status' },
      'This server shows its results to holders of an API token ("polab token create" makes ',
      'one; any role may read). The page keeps it until this tab closes.',
    ),
    form,
  );
  root.setAttribute('aria-busy', 'false');
  token.focus();
}

function showSignOut() {
  document.getElementById('sign-out').hidden = storedToken() == null;
}

function signOut() {
  sessionStorage.removeItem(TOKEN_KEY);
  closeStream();
  start();
}

// ---- Live changes: one GET /api/stream (contract section 2) per page, read with fetch, since
// EventSource cannot send the Authorization header, and shared by every view that follows it.

const stream = {
  /** What the views follow: `{wants(type, change), poke()}`. */
  followers: new Set(),
  /** The id of the last event read: a reconnection resumes after it. */
  lastId: null,
  /** Aborts the open stream. */
  reading: null,
  /** Closes the stream a while after the last follower left. */
  linger: null,
};

function openStream() {
  clearTimeout(stream.linger);
  if (stream.reading) return;
  stream.reading = new AbortController();
  readStream(stream.reading.signal);
}

function closeStream() {
  clearTimeout(stream.linger);
  stream.reading?.abort();
  stream.reading = null;
}

/** Reads the stream until `signal` aborts, reconnecting after a drop with backoff. */
async function readStream(signal) {
  let failures = 0;
  let connected = false;
  while (!signal.aborted) {
    try {
      const headers = { Accept: 'text/event-stream' };
      if (stream.lastId != null) headers['Last-Event-ID'] = stream.lastId;
      const response = await authorised('/api/stream', { signal, headers });
      if (!response.ok) throw new Error(await failure('/api/stream', response));
      // Without an event id to resume from, what changed while the stream was down is unknown.
      if (connected && stream.lastId == null) dispatch('reset', '{}');
      connected = true;
      failures = 0;
      await readEvents(response.body);
    } catch (e) {
      if (signal.aborted) return;
      if (e instanceof SignInNeeded) {
        signIn(e);
        return;
      }
    }
    await pause(RECONNECT_MS[Math.min(failures++, RECONNECT_MS.length - 1)], signal);
  }
}

/** The next chunk of `reader`, or a failure (the stream cancelled) after `ms` of silence. */
function readWithin(reader, ms) {
  let timer;
  const silence = new Promise((_, reject) => {
    timer = setTimeout(() => {
      reader.cancel();
      reject(new Error('the stream went silent'));
    }, ms);
  });
  return Promise.race([reader.read(), silence]).finally(() => clearTimeout(timer));
}

/** Parses server-sent events from `body` and dispatches them, until it ends. */
async function readEvents(body) {
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = '';
  let type = '';
  let data = [];
  let id = null;
  for (;;) {
    const { value, done } = await readWithin(reader, STREAM_SILENCE_MS);
    if (done) return;
    buffer += value;
    const lines = buffer.split(/\r?\n/);
    buffer = lines.pop();
    for (const line of lines) {
      if (line === '') {
        // A blank line ends an event.
        if (id != null) stream.lastId = id;
        if (data.length) dispatch(type || 'message', data.join('\n'));
        [type, data, id] = ['', [], null];
        continue;
      }
      if (line.startsWith(':')) continue; // a comment: the keep-alive
      const colon = line.indexOf(':');
      const name = colon < 0 ? line : line.slice(0, colon);
      const text = colon < 0 ? '' : line.slice(colon + 1).replace(/^ /, '');
      if (name === 'event') type = text;
      else if (name === 'data') data.push(text);
      else if (name === 'id') id = text;
    }
  }
}

/** Pokes the followers an event concerns; a `reset` concerns every one. */
function dispatch(type, text) {
  const change = parseJson(text) ?? {};
  for (const follower of [...stream.followers]) {
    if (type === 'reset' || follower.wants(type, change)) follower.poke();
  }
}

/** Runs `refresh` now, and again after each change of the stream that `wants(type, change)`, at
 * most once per REFRESH_MS, until `signal` aborts. A failed run shows on `problem` until a run
 * succeeds. Returns the first run, which never fails. */
function follow(signal, wants, refresh, problem) {
  let running = null;
  let again = false;
  let timer = null;
  let last = 0;
  const run = () => {
    timer = null;
    last = Date.now();
    running = refresh().then(
      () => {
        problem.hidden = true;
      },
      (e) => {
        if (signal.aborted) return;
        if (e instanceof SignInNeeded) signIn(e);
        else showProblem(problem, e.message);
      },
    );
    return running.finally(() => {
      running = null;
      if (again) {
        again = false;
        poke();
      }
    });
  };
  const poke = () => {
    if (signal.aborted || timer) return;
    if (running) {
      again = true;
      return;
    }
    timer = setTimeout(run, Math.max(0, last + REFRESH_MS - Date.now()));
  };
  const follower = { wants, poke };
  stream.followers.add(follower);
  openStream();
  signal.addEventListener('abort', () => {
    clearTimeout(timer);
    stream.followers.delete(follower);
    if (!stream.followers.size) {
      clearTimeout(stream.linger);
      stream.linger = setTimeout(closeStream, STREAM_LINGER_MS);
    }
  });
  return run();
}

// ---- Charts: uPlot draws /api/aggregate's series (the server's SVG draws the same) in the
// browser, with values on hover, drag to zoom, double-click to reset and groups toggled from
// the legend.

/** The exponential moving average of `values` with weight `w` on the past (0: unchanged), as
 * the server smooths. */
function smooth(values, w) {
  let state = null;
  return values.map((v) => {
    state = state == null ? v : w * state + (1 - w) * v;
    return state;
  });
}

/** What a chart draws of one group, as the server's SVG does: its smoothed mean and band, less
 * the points a log axis has no place for; `index` maps x to the point. */
function drawnLine(group, label, { band, smoothing, logX, logY }) {
  const y = smooth(group.mean, smoothing);
  const spread = smooth(group.std, smoothing);
  const lo = band === 'minmax' ? smooth(group.min, smoothing) : y.map((m, k) => m - spread[k]);
  const hi = band === 'minmax' ? smooth(group.max, smoothing) : y.map((m, k) => m + spread[k]);
  const kept = group.x
    .map((_, k) => k)
    .filter((k) => (!logX || group.x[k] > 0) && (!logY || y[k] > 0));
  const at = (values) => kept.map((k) => values[k]);
  const line = { label, x: at(group.x), y: at(y), spread: at(spread), lo: at(lo), hi: at(hi) };
  // On a log axis the band's lower edge may cross zero: it stops at the line.
  if (logY) line.lo = line.lo.map((v, k) => (v > 0 ? v : line.y[k]));
  line.index = new Map(line.x.map((x, k) => [x, k]));
  return line;
}

/** A line's value at its point `k`, with its band as the legend shows it. */
function lineValue(line, k, band) {
  if (band === 'std') return meanSpread(line.y[k], line.spread[k]);
  if (band === 'minmax') return `${num(line.y[k])} (${num(line.lo[k])} to ${num(line.hi[k])})`;
  return num(line.y[k]);
}

/** A chart axis: `size` pixels wide beside the plot, uPlot's own when absent. */
const axis = (label, size) => ({
  label,
  ...(size && { size }),
  stroke: '#4a5263',
  font: '12px system-ui, sans-serif',
  labelFont: '12px system-ui, sans-serif',
  grid: { stroke: '#eceff3' },
  ticks: { stroke: '#d9dee7' },
  values: (_u, splits) => splits.map((v) => (v == null ? '' : tickFormat.format(v))),
});

/** A chart of `query` (the executions filter, metric, x and group_by, and how to draw: band,
 * smooth, log_x, log_y), drawn from /api/aggregate and drawn again after each change that
 * `wants`, until `signal` aborts. `figure.dataset.points` counts the points drawn. Returns the
 * figure and its first drawing. */
/** The wheel zooms the x axis about the cursor and a shift-drag pans it (a plain drag selects
 * a range to zoom into, double-click zooms out: uPlot's own). A log axis zooms and pans in
 * log space, evenly. `moved` is told of each change. */
function wheelAndPan(u, moved) {
  const log = u.scales.x.distr === 3;
  const into = (v) => (log ? Math.log10(v) : v);
  const back = (v) => (log ? 10 ** v : v);
  const range = () => [into(u.scales.x.min), into(u.scales.x.max)];
  const show = (lo, hi) => {
    u.setScale('x', { min: back(lo), max: back(hi) });
    moved();
  };
  u.over.addEventListener(
    'wheel',
    (e) => {
      e.preventDefault();
      const [lo, hi] = range();
      const at = lo + (e.offsetX / u.over.clientWidth) * (hi - lo);
      const factor = e.deltaY < 0 ? 0.8 : 1.25;
      show(at - (at - lo) * factor, at + (hi - at) * factor);
    },
    { passive: false },
  );
  // Caught before uPlot's own drag, which a shift-drag would otherwise start.
  u.over.addEventListener(
    'mousedown',
    (e) => {
      if (!e.shiftKey) return;
      e.preventDefault();
      e.stopPropagation();
      const [lo, hi] = range();
      const perPixel = (hi - lo) / u.over.clientWidth;
      const move = (m) => {
        const shift = (m.clientX - e.clientX) * perPixel;
        show(lo - shift, hi - shift);
      };
      const up = () => {
        removeEventListener('mousemove', move);
        removeEventListener('mouseup', up);
      };
      addEventListener('mousemove', move);
      addEventListener('mouseup', up);
    },
    true,
  );
}

function liveChart(query, { caption, id, height, yLabel }, signal, wants) {
  const metric = query.get('metric');
  const style = {
    band: query.get('band') ?? 'std',
    smoothing: Number(query.get('smooth')) || 0,
    logX: query.get('log_x') === 'true',
    logY: query.get('log_y') === 'true',
  };
  const xName = query.get('x') ?? 'step';
  const aggregate = new URLSearchParams([...query].filter(([k]) => !STYLE_KEYS.includes(k)));
  if (!aggregate.has('buckets')) aggregate.set('buckets', CHART_BUCKETS);
  const perGroup = style.band === 'none' ? 1 : 3; // mean, or mean, lower and upper edge
  const box = el('div', { class: 'plot' });
  const legend = el('div', { class: 'legend' });
  const problem = el('p', { class: 'error', hidden: true });
  const figure = el(
    'figure',
    { class: 'chart', id },
    caption && el('figcaption', {}, caption),
    box,
    legend,
    problem,
  );
  const hidden = new Set(); // labels of the groups switched off in the legend
  let plot = null;
  let lines = [];
  let zoomed = false;
  let entries = [];
  let at = null;

  const seriesOf = (i) => Array.from({ length: perGroup }, (_, s) => 1 + i * perGroup + s);

  // The legend: each group's value at the cursor, or its last one when the cursor is away.
  const showValues = (u) => {
    const idx = u.cursor.idx;
    at.textContent = idx == null ? 'last' : `${X_LABELS[xName]} ${num(u.data[0][idx])}`;
    lines.forEach((line, i) => {
      const [mean] = seriesOf(i);
      const x = idx == null ? line.x.at(-1) : u.data[0][u.cursor.idxs?.[mean] ?? idx];
      const k = line.index.get(x);
      const value = entries[i].querySelector('.value');
      value.textContent = k == null ? '—' : lineValue(line, k, style.band);
      value.dataset.x = k == null ? '' : x;
    });
  };

  const toggle = (i) => {
    const show = hidden.has(lines[i].label);
    if (show) hidden.delete(lines[i].label);
    else hidden.add(lines[i].label);
    for (const s of seriesOf(i)) plot.setSeries(s, { show });
    entries[i].setAttribute('aria-pressed', String(show));
  };

  const draw = (data) => {
    const series = [{}];
    const bands = [];
    lines.forEach((line, i) => {
      const colour = PALETTE[i % PALETTE.length];
      const show = !hidden.has(line.label);
      series.push({ label: line.label, stroke: colour, width: 2, show });
      if (perGroup === 3) {
        const edge = { stroke: 'transparent', width: 0, show, points: { show: false } };
        series.push(
          { ...edge, label: `${line.label} low` },
          { ...edge, label: `${line.label} high` },
        );
        bands.push({ series: [series.length - 1, series.length - 2], fill: `${colour}2e` });
      }
    });
    at = el('span', { class: 'at' });
    entries = lines.map((line, i) => {
      const swatch = el('span', { class: 'swatch' });
      swatch.style.background = PALETTE[i % PALETTE.length];
      return el(
        'button',
        {
          type: 'button',
          class: 'entry',
          'aria-pressed': String(!hidden.has(line.label)),
          title: 'show or hide this group',
          onclick: () => toggle(i),
        },
        swatch,
        el('span', { class: 'label' }, line.label),
        el('span', { class: 'value' }),
      );
    });
    legend.replaceChildren(at, ...entries);
    plot?.destroy();
    plot = new uPlot(
      {
        width: box.clientWidth || 600,
        height,
        series,
        bands,
        legend: { show: false },
        scales: { x: { time: false, distr: style.logX ? 3 : 1 }, y: { distr: style.logY ? 3 : 1 } },
        axes: [axis(X_LABELS[xName]), axis(yLabel, 60)],
        cursor: { drag: { x: true, y: false } },
        hooks: {
          setCursor: [showValues],
          setSelect: [
            (u) => {
              if (u.select.width > 0) zoomed = true;
            },
          ],
          // The x range shown, for whoever reads the page (the browser test).
          setScale: [
            (u, key) => {
              if (key === 'x') figure.dataset.range = `${u.scales.x.min},${u.scales.x.max}`;
            },
          ],
          ready: [
            (u) =>
              wheelAndPan(u, () => {
                zoomed = true;
              }),
          ],
        },
      },
      data,
      box,
    );
    plot.over.addEventListener('dblclick', () => {
      zoomed = false;
    });
  };

  const refresh = async () => {
    const groups = await api(`/api/aggregate?${aggregate}`, signal);
    const next = groups
      .map((g) => drawnLine(g, groupLabel(g.key, metric), style))
      .filter((line) => line.x.length);
    figure.dataset.points = next.reduce((n, line) => n + line.x.length, 0);
    if (!next.length) {
      plot?.destroy();
      plot = null;
      legend.replaceChildren();
      box.replaceChildren(el('p', { class: 'empty' }, `No point of ${metric} here (yet).`));
      return;
    }
    const data = uPlot.join(
      next.map((l) => (perGroup === 1 ? [l.x, l.y] : [l.x, l.y, l.lo, l.hi])),
    );
    const sameGroups =
      plot && next.length === lines.length && next.every((l, i) => l.label === lines[i].label);
    lines = next;
    if (sameGroups) {
      // A zoomed chart keeps its zoom as points arrive.
      plot.setData(data, !zoomed);
    } else {
      box.replaceChildren();
      zoomed = false;
      draw(data);
    }
    showValues(plot);
  };

  const resize = new ResizeObserver(() => plot?.setSize({ width: box.clientWidth, height }));
  resize.observe(box);
  signal.addEventListener('abort', () => {
    resize.disconnect();
    plot?.destroy();
  });
  return { figure, drawn: follow(signal, wants, refresh, problem) };
}

// ---- Parallel coordinates: the settings of a grid against a figure of its results, drawn in
// SVG.

/** The order of a setting's values on an axis: numbers, strings, booleans, the rest, none. */
function compareSettings(a, b) {
  const rank = (v) => (v === null ? 4 : ({ number: 0, string: 1, boolean: 2 }[typeof v] ?? 3));
  return (
    rank(a) - rank(b) ||
    (typeof a === 'number' ? a - b : settingValue(a).localeCompare(settingValue(b)))
  );
}

/** Ticks at round numbers between `lo` and `hi` (powers of ten on a log axis). */
function roundTicks(lo, hi, log) {
  if (log) {
    const ticks = [];
    for (let e = Math.ceil(Math.log10(lo)); e <= Math.floor(Math.log10(hi)); e++)
      ticks.push(10 ** e);
    return ticks.length ? ticks : [lo, hi];
  }
  if (hi === lo) return [lo];
  const rough = (hi - lo) / 5;
  const unit = 10 ** Math.floor(Math.log10(rough));
  const step = unit * ([1, 2, 5].find((f) => f * unit >= rough) ?? 10);
  const ticks = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) ticks.push(t);
  return ticks;
}

/** An axis of numbers: linear, or logarithmic for positive values spanning two decades or more
 * (learning rates). Ticks at the values themselves when `atValues` and they are few. */
function numberAxis(label, values, atValues) {
  const lo = Math.min(...values);
  const hi = Math.max(...values);
  const log = lo > 0 && hi / lo >= 100;
  const t = log ? Math.log10 : (v) => v;
  const position = (v) => (hi === lo ? 0.5 : (t(v) - t(lo)) / (t(hi) - t(lo)));
  const distinct = [...new Set(values)].sort((a, b) => a - b);
  const ticks = atValues && distinct.length <= 12 ? distinct : roundTicks(lo, hi, log);
  return { label, position, ticks: ticks.map((v) => [position(v), num(v)]) };
}

/** An axis of a setting: numbers on a number axis, anything else (strings, none) at evenly
 * spaced ticks. */
function settingAxis(label, values) {
  if (values.every((v) => typeof v === 'number')) return numberAxis(label, values, true);
  const distinct = [...new Map(values.map((v) => [JSON.stringify(v), v])).values()].sort(
    compareSettings,
  );
  const at = new Map(distinct.map((v, i) => [JSON.stringify(v), i / (distinct.length - 1)]));
  return {
    label,
    position: (v) => at.get(JSON.stringify(v)),
    ticks: distinct.map((v) => [at.get(JSON.stringify(v)), settingText(v)]),
  };
}

/** The setting paths whose values differ among `executions` (a missing one counts as none),
 * the seed last. */
function varyingSettings(executions) {
  const paths = [...new Set(executions.flatMap((x) => Object.keys(x.params)))].sort();
  const varying = paths.filter(
    (p) => new Set(executions.map((x) => JSON.stringify(x.params[p] ?? null))).size > 1,
  );
  return [...varying.filter((p) => p !== 'seed'), ...varying.filter((p) => p === 'seed')];
}

/** The colour of a figure at `f` in [0, 1], between FIGURE_COLOURS. */
function figureColour(f) {
  const scaled = Math.min(Math.max(f, 0), 1) * (FIGURE_COLOURS.length - 1);
  const i = Math.min(Math.floor(scaled), FIGURE_COLOURS.length - 2);
  const rgb = (hex) => [1, 3, 5].map((at) => parseInt(hex.slice(at, at + 2), 16));
  const [a, b] = [rgb(FIGURE_COLOURS[i]), rgb(FIGURE_COLOURS[i + 1])];
  const mix = a.map((c, j) => Math.round(c + (b[j] - c) * (scaled - i)));
  return `rgb(${mix.join(',')})`;
}

/** Parallel coordinates of `executions` (with `metrics[spec]`): an axis per setting `paths`
 * names and one for the figure, a line per execution coloured by its figure (grey without one,
 * ending at the last setting), the highest figures drawn last. */
function parallelCoordinates(executions, paths, spec) {
  const figureOf = (x) => x.metrics?.[spec] ?? null;
  const figures = executions.map(figureOf).filter((v) => v != null);
  const axes = paths.map((p) =>
    settingAxis(
      p,
      executions.map((x) => x.params[p] ?? null),
    ),
  );
  const metricAxis = figures.length ? numberAxis(spec, figures, false) : null;
  if (metricAxis) axes.push(metricAxis);
  const [width, height] = [Math.max(640, 170 * axes.length), 440];
  const [top, bottom, left, right] = [56, height - 28, 110, width - 110];
  const xOf = (i) =>
    axes.length === 1 ? (left + right) / 2 : left + (i * (right - left)) / (axes.length - 1);
  const yOf = (position) => bottom - position * (bottom - top);

  const ordered = [...executions].sort(
    (a, b) => (figureOf(a) ?? -Infinity) - (figureOf(b) ?? -Infinity),
  );
  const lines = ordered.map((x) => {
    const figure = figureOf(x);
    const points = paths.map((p, i) => [xOf(i), yOf(axes[i].position(x.params[p] ?? null))]);
    if (figure != null) points.push([xOf(axes.length - 1), yOf(metricAxis.position(figure))]);
    const settings = paths.map((p) => `${p}=${settingText(x.params[p] ?? null)}`).join(', ');
    return svgEl(
      'a',
      { href: `#/executions/${x.id}`, class: 'execution', dataset: { id: x.id } },
      svgEl('path', {
        d: `M${points.map(([px, py]) => `${px.toFixed(1)},${py.toFixed(1)}`).join('L')}`,
        stroke: figure == null ? NO_FIGURE_COLOUR : figureColour(metricAxis.position(figure)),
      }),
      svgEl('title', {}, `execution ${x.id}: ${settings}; ${spec} = ${num(figure)}`),
    );
  });

  const drawnAxes = axes.map((a, i) => {
    const x = xOf(i);
    const isMetric = a === metricAxis;
    return svgEl(
      'g',
      { class: isMetric ? 'axis figure' : 'axis' },
      isMetric
        ? svgEl('rect', {
            x: x - 4,
            y: top,
            width: 8,
            height: bottom - top,
            fill: 'url(#figure-scale)',
          })
        : svgEl('line', { x1: x, x2: x, y1: top, y2: bottom }),
      svgEl('text', { class: 'label', x, y: top - 24, 'text-anchor': 'middle' }, a.label),
      a.ticks.map(([position, text]) =>
        svgEl(
          'text',
          { x: x - 9, y: yOf(position), 'text-anchor': 'end', 'dominant-baseline': 'middle' },
          text,
        ),
      ),
    );
  });

  return svgEl(
    'svg',
    {
      id: 'parallel',
      viewBox: `0 0 ${width} ${height}`,
      width,
      height,
      role: 'img',
      'aria-label': `${spec} against ${paths.join(', ')}`,
    },
    svgEl(
      'defs',
      {},
      svgEl(
        'linearGradient',
        { id: 'figure-scale', x1: 0, y1: 1, x2: 0, y2: 0 },
        FIGURE_COLOURS.map((colour, i) =>
          svgEl('stop', { offset: i / (FIGURE_COLOURS.length - 1), 'stop-color': colour }),
        ),
      ),
    ),
    svgEl('g', { class: 'lines' }, lines),
    drawnAxes,
  );
}

// ---- Views: each gets the view's element, the hash query and a signal that aborts when the
// page leaves the view (fetches and following the stream stop with it).

async function experimentsView(root, _query, signal) {
  const status = el('p', { class: 'status' });
  const problem = problemLine();
  const rows = el('tbody');
  root.append(
    el('h1', {}, 'Experiments'),
    status,
    problem,
    el(
      'table',
      { id: 'experiments' },
      el(
        'thead',
        {},
        el(
          'tr',
          {},
          ['ID', 'Name', 'Tags', 'Submitted'].map((h) => el('th', {}, h)),
          [...JOB_STATES, 'total'].map((s) => el('th', { class: 'num' }, s)),
          el('th', {}, ''),
        ),
      ),
      rows,
    ),
  );
  const show = async () => {
    const experiments = await api('/api/experiments', signal);
    rows.replaceChildren(...experiments.map(experimentRow));
    status.textContent = experiments.length
      ? `${plural(experiments.length, 'experiment')} · updated ${time(Date.now())}`
      : 'No experiments yet: submit one with "polab submit".';
  };
  await follow(signal, (type) => type === 'job', show, problem);
}

function experimentRow(x) {
  const filter = { experiment: x.id };
  const executions = hashFor('executions', filter);
  const total = JOB_STATES.reduce((sum, s) => sum + x.jobs[s], 0);
  return el(
    'tr',
    {},
    el('td', { class: 'num' }, el('a', { href: executions }, x.id)),
    el('td', {}, el('a', { href: executions }, x.name)),
    el(
      'td',
      {},
      x.tags.map((tag) => el('a', { class: 'tag', href: hashFor('executions', { tag }) }, tag)),
    ),
    el('td', {}, time(x.created_at)),
    JOB_STATES.map((s) =>
      el('td', { class: `num state-${s}${x.jobs[s] ? '' : ' zero'}` }, x.jobs[s]),
    ),
    el('td', { class: 'num' }, total),
    el(
      'td',
      { class: 'links' },
      el('a', { href: hashFor('compare', filter) }, 'compare'),
      el('a', { href: hashFor('tables', filter) }, 'table'),
      el('a', { href: hashFor('grid', filter) }, 'grid'),
    ),
  );
}

async function executionsView(root, query, signal) {
  const limit = Number(query.get('limit')) || PAGE_SIZE;
  const offset = Number(query.get('offset')) || 0;
  const sort = query.get('sort') ?? '-id';
  const columns = query.getAll('column');
  const filter = [...query].filter(([k]) => !LIST_KEYS.includes(k));
  const extra = filter.filter(([k]) => !FILTER_FIELDS.includes(k));

  const problem = problemLine();
  const text = (name, placeholder) =>
    el('input', { name, value: query.get(name) ?? '', placeholder });
  const form = el(
    'form',
    { class: 'filter', id: 'filter' },
    field(
      'Experiment',
      el('input', {
        name: 'experiment',
        type: 'number',
        min: 1,
        value: query.get('experiment') ?? '',
      }),
    ),
    field('Env', text('env', 'POCanon16-v0')),
    field('Encoder', text('encoder', 'mlp')),
    field(
      'State',
      select(
        'state',
        [['', 'any'], ...EXECUTION_STATES.map((s) => [s, s])],
        query.get('state') ?? '',
      ),
    ),
    field('Tag', text('tag')),
    field(
      'Settings and results',
      el('input', {
        name: 'params',
        value: formatPairs(extra, ' '),
        placeholder: 'param.agent.cost_limit=5 metric.final/test/return>100',
      }),
      { class: 'wide', title: 'param.PATH=VALUE, metric.SPEC OP NUMBER (OP: < <= > >= = !=)' },
    ),
    el(
      'div',
      { class: 'buttons' },
      el('button', { type: 'submit' }, 'Filter'),
      el('a', { href: '#/executions' }, 'clear'),
    ),
    problem,
  );
  form.addEventListener('submit', (event) => {
    event.preventDefault();
    const next = new URLSearchParams();
    for (const name of FILTER_FIELDS) {
      const value = form.elements[name].value.trim();
      if (value) next.set(name, value);
    }
    try {
      for (const [k, v] of parsePairs(form.elements.params.value)) next.append(k, v);
    } catch (e) {
      showProblem(problem, e.message);
      return;
    }
    // A new filter starts at the first page, in the same order, with the same columns.
    for (const k of ['sort', 'limit']) if (query.has(k)) next.set(k, query.get(k));
    for (const spec of columns) next.append('column', spec);
    go('executions', next);
  });

  // A link to the same list with one change, from the first page.
  const linkWith = (changes) => {
    const q = new URLSearchParams(query);
    q.delete('offset');
    for (const [k, v] of Object.entries(changes)) q.set(k, v);
    return hashFor('executions', q);
  };
  // Result columns: chosen here, listed as column=SPEC in the hash.
  const picker = specPicker('');
  const addColumn = el(
    'form',
    { class: 'filter', id: 'columns' },
    picker.inputs,
    el('div', { class: 'buttons' }, el('button', { type: 'submit' }, 'Add a result column')),
  );
  addColumn.addEventListener('submit', (event) => {
    event.preventDefault();
    const spec = picker.spec();
    if (!spec || columns.includes(spec)) return;
    const q = new URLSearchParams(query);
    q.delete('offset');
    q.append('column', spec);
    go('executions', q);
  });
  const withoutColumn = (spec) => {
    const q = new URLSearchParams(query);
    q.delete('offset');
    q.delete('column');
    for (const c of columns) if (c !== spec) q.append('column', c);
    if (sort.replace(/^-/, '') === `metric.${spec}`) q.delete('sort');
    return hashFor('executions', q);
  };

  const refreshProblem = problemLine();
  const results = el('div', { id: 'results' });
  root.append(el('h1', {}, 'Executions'), form, addColumn, refreshProblem, results);

  // A heading that sorts by `key` (`-key`: descending) when clicked, and the other way when
  // clicked again; no key: it does not sort.
  const header = (label, key, attrs = {}, ...extras) => {
    if (key == null) return el('th', attrs, label);
    const bare = key.replace(/^-/, '');
    const reverse = key === bare ? `-${bare}` : bare;
    const direction = sort === bare ? 'ascending' : sort === `-${bare}` ? 'descending' : null;
    return el(
      'th',
      { ...attrs, 'aria-sort': direction },
      el(
        'a',
        { href: linkWith({ sort: sort === key ? reverse : key }), title: `sort by ${label}` },
        label,
        direction && (direction === 'ascending' ? ' ▲' : ' ▼'),
      ),
      extras,
    );
  };
  const settingsColumns = [
    ['id', 'ID'],
    ['experiment_id', 'Exp.'],
    ['state', 'State'],
    ['env', 'Env'],
    ['encoder', 'Encoder'],
    ['seed', 'Seed'],
    ['params', 'Settings'],
  ];
  const runColumns = [
    ['attempt', 'Attempt'],
    ['worker', 'Worker'],
    ['started_at', 'Started'],
    ['ended_at', 'Ended'],
  ];
  const headers = [
    ...settingsColumns.map(([key, label]) =>
      header(label, SORT_COLUMNS.includes(key) ? key : null),
    ),
    // Results sort best first: highest first, that is.
    ...columns.map((spec) =>
      header(
        spec,
        `-metric.${spec}`,
        { class: 'num', dataset: { metric: spec } },
        el('a', { class: 'remove', href: withoutColumn(spec), title: 'remove this column' }, '×'),
      ),
    ),
    ...runColumns.map(([key, label]) => header(label, SORT_COLUMNS.includes(key) ? key : null)),
  ];
  const cell = (x, key) => {
    switch (key) {
      case 'id':
        return el('a', { href: `#/executions/${x.id}` }, x.id);
      case 'experiment_id':
        return el('a', { href: linkWith({ experiment: x.experiment_id }) }, x.experiment_id);
      case 'state':
        return el('span', { class: `state state-${x.state}`, title: x.error ?? null }, x.state);
      case 'params':
        return settings(x.params, (path, value) => linkWith({ [`param.${path}`]: value }));
      case 'started_at':
        return time(x.started_at);
      case 'ended_at':
        return time(x.ended_at);
      default:
        return x[key];
    }
  };
  const numeric = ['id', 'experiment_id', 'seed', 'attempt'];
  const td = (x, key) =>
    el('td', { dataset: { col: key }, class: numeric.includes(key) ? 'num' : null }, cell(x, key));
  const row = (x) =>
    el(
      'tr',
      {},
      settingsColumns.map(([key]) => td(x, key)),
      columns.map((spec) =>
        el('td', { class: 'num', dataset: { metric: spec } }, num(x.metrics?.[spec])),
      ),
      runColumns.map(([key]) => td(x, key)),
    );

  const pageLink = (rel, label, to, enabled) => {
    if (!enabled) return el('span', { class: 'disabled' }, label);
    const q = new URLSearchParams(query);
    if (to > 0) q.set('offset', to);
    else q.delete('offset');
    return el('a', { href: hashFor('executions', q), rel }, label);
  };
  const request = new URLSearchParams(query);
  request.set('limit', limit);
  const show = async () => {
    const page = await api(`/api/executions?${request}`, signal);
    const total = el('p', { class: 'status', id: 'total' }, plural(page.total, 'execution'));
    if (!page.items.length) {
      results.replaceChildren(
        total,
        el('p', { class: 'empty' }, 'No execution matches this filter.'),
      );
      return;
    }
    results.replaceChildren(
      total,
      el(
        'table',
        { id: 'executions' },
        el('thead', {}, el('tr', {}, headers)),
        el('tbody', {}, page.items.map(row)),
      ),
      el(
        'p',
        { class: 'pager' },
        pageLink('prev', '← Prev', Math.max(0, offset - limit), offset > 0),
        ` ${offset + 1}–${offset + page.items.length} of ${page.total} `,
        pageLink('next', 'Next →', offset + limit, offset + limit < page.total),
      ),
    );
  };
  // Results change with every batch: a list that shows, filters or sorts by them follows those.
  const byResults =
    columns.length > 0 || sort.includes('metric.') || filter.some(([k]) => k.startsWith('metric.'));
  const wants = (type, change) =>
    concerns(query, change) && (type === 'job' || (byResults && type === 'points'));
  await Promise.all([
    follow(signal, wants, show, refreshProblem),
    listMetrics(picker.select, filter, picker.series, PREFERRED_RESULTS, signal).catch((e) => {
      if (!signal.aborted) showProblem(refreshProblem, `Could not list the metrics: ${e.message}`);
    }),
  ]);
}

/** An execution's settings (but the seed, env and encoder) as links that filter by them. */
function settings(params, link) {
  return Object.entries(params)
    .filter(([path]) => !OWN_COLUMN_PATHS.includes(path))
    .map(([path, value]) =>
      el(
        'a',
        { class: 'setting', href: link(path, JSON.stringify(value)), title: 'filter by this' },
        `${path}=${settingText(value)}`,
      ),
    );
}

async function executionView(root, id, signal) {
  const fields = el('tbody');
  const series = el('tbody');
  const config = el('pre', { class: 'config' });
  const charts = el('div', { class: 'charts' });
  const artifacts = el('tbody');
  const artifactProblem = el('span', { class: 'error', role: 'alert', hidden: true });
  const policyLink = el('p', { class: 'downloads' });
  const noArtifacts = el('p', { class: 'empty' }, 'No checkpoint or policy yet.');
  const add = select('add', [], '');
  const noMetrics = el('p', { class: 'empty' }, 'No metrics yet.');
  const title = el('h1', {}, `Execution ${id}`);
  const problem = problemLine();
  // Shown once the execution is in: an unknown id shows only the problem.
  const body = el('div', { hidden: true });
  root.append(title, problem, body);
  body.append(
    el('table', { class: 'fields' }, fields),
    el('h2', {}, 'Charts'),
    charts,
    el('p', {}, add),
    noMetrics,
    el('h2', {}, 'Series'),
    el(
      'table',
      { id: 'series' },
      el('thead', {}, el('tr', {}, el('th', {}, 'Series'), el('th', { class: 'num' }, 'Points'))),
      series,
    ),
    el('h2', {}, 'Policy and checkpoints'),
    policyLink,
    noArtifacts,
    el(
      'table',
      { id: 'artifacts' },
      el(
        'thead',
        {},
        el(
          'tr',
          {},
          el('th', {}, 'Kind'),
          el('th', { class: 'num' }, 'Step'),
          el('th', { class: 'num' }, 'Attempt'),
          el('th', { class: 'num' }, 'Size'),
          el('th', {}, ''),
        ),
      ),
      artifacts,
    ),
    artifactProblem,
    el('h2', {}, 'Resolved configuration'),
    config,
  );
  const save = tokenDownload(artifactProblem, (link) => link.dataset.kind);

  const charted = new Set();
  let executionId;
  const addChart = (metric) => {
    charted.add(metric);
    const query = new URLSearchParams({
      id: executionId,
      metric,
      x: 'step',
      group_by: '',
      band: 'none',
    });
    const wants = (type, change) =>
      type === 'points' && change.execution === executionId && change.names?.includes(metric);
    const chart = liveChart(query, { caption: metric, height: 240 }, signal, wants);
    charts.append(chart.figure);
    return chart.drawn;
  };
  add.addEventListener('change', () => {
    if (!add.value) return;
    addChart(add.value);
    add.selectedOptions[0].remove();
    add.value = '';
  });

  const show = async () => {
    const x = await api(`/api/executions/${encodeURIComponent(id)}`, signal);
    executionId = x.id;
    title.textContent = `Execution ${x.id}`;
    const params = settings(x.params, (path, v) => hashFor('executions', { [`param.${path}`]: v }));
    fields.replaceChildren(
      ...[
        [
          'Experiment',
          el(
            'a',
            { href: hashFor('executions', { experiment: x.experiment_id }) },
            x.experiment_id,
          ),
        ],
        ['Job', x.job_id],
        ['Attempt', x.attempt],
        ['State', el('span', { class: `state state-${x.state}` }, x.state)],
        ['Env', x.env],
        ['Encoder', x.encoder],
        ['Seed', x.seed],
        ['Settings', params.length ? params : '—'],
        ['Worker', x.worker],
        ['Version', x.version],
        ['Image', x.image ?? '—'],
        ['Started', time(x.started_at)],
        [
          'Ended',
          x.ended_at == null
            ? '—'
            : `${time(x.ended_at)} (after ${duration(x.ended_at - x.started_at)})`,
        ],
        x.error && ['Error', el('pre', { class: 'error' }, x.error)],
      ]
        .filter(Boolean)
        .map(([k, v]) => el('tr', {}, el('th', {}, k), el('td', {}, v))),
    );
    series.replaceChildren(
      ...x.series.map((s) =>
        el('tr', {}, el('td', {}, s.name), el('td', { class: 'num' }, s.points)),
      ),
    );
    config.textContent = JSON.stringify(x.config, null, 2);
    const held = await api(`/api/executions/${x.id}/artifacts`, signal);
    const link = (href, kind, name, text) =>
      el('a', { href, download: name, dataset: { kind }, onclick: save }, text);
    const policy = held.find((a) => a.kind === 'policy');
    policyLink.replaceChildren(
      ...(policy
        ? [
            link(
              `/api/executions/${x.id}/policy`,
              'policy',
              `polab-execution${x.id}-policy.tar`,
              x.state === 'succeeded' ? 'Download the final policy' : 'Download the latest policy',
            ),
            ` (step ${policy.step}; run it with `,
            el('code', {}, 'polab eval --policy FILE'),
            ')',
          ]
        : []),
    );
    noArtifacts.hidden = held.length > 0;
    artifacts.closest('table').hidden = held.length === 0;
    artifacts.replaceChildren(
      ...held.map((a) =>
        el(
          'tr',
          {},
          el('td', {}, a.kind),
          el('td', { class: 'num' }, a.step),
          el('td', { class: 'num' }, a.attempt),
          el('td', { class: 'num' }, bytes(a.size)),
          el(
            'td',
            {},
            link(
              `/api/artifacts/${a.id}`,
              a.kind,
              `polab-job${a.job_id}-${a.kind}-${a.step}.tar`,
              'download',
            ),
          ),
        ),
      ),
    );
    const names = x.series.map((s) => s.name);
    // A running execution's main metrics get their charts as their first points arrive.
    const drawn = DETAIL_METRICS.filter((m) => names.includes(m) && !charted.has(m)).map(addChart);
    add.replaceChildren(
      ...options(
        [['', 'Add a chart…'], ...names.filter((n) => !charted.has(n)).map((n) => [n, n])],
        '',
      ),
    );
    add.hidden = names.length === 0;
    noMetrics.hidden = names.length > 0;
    body.hidden = false;
    await Promise.all(drawn);
  };
  // The execution changes state (job events) and gains series and points (points events).
  const wants = (_type, change) => executionId == null || change.execution === executionId;
  await follow(signal, wants, show, problem);
}

/** The group_by field and its "one group" box. Absent group_by: every varying setting but the
 * seed; `group_by=` (empty): one group of all. */
function groupByFields(query) {
  const one = query.has('group_by') && query.get('group_by') === '';
  const paths = el('input', {
    name: 'group_by',
    value: one ? '' : (query.get('group_by') ?? ''),
    placeholder: 'every varying setting',
    disabled: one,
  });
  const box = el('input', { type: 'checkbox', name: 'one_group', checked: one });
  box.addEventListener('change', () => {
    paths.disabled = box.checked;
  });
  return {
    inputs: [
      field('Group by', paths, {
        title: 'comma separated setting paths, such as agent.cost_limit,env',
      }),
      el('label', { class: 'check' }, box, 'one group'),
    ],
    /** Puts the choice into `q`. */
    apply(q) {
      const value = paths.value.replace(/\s+/g, '');
      if (box.checked) q.set('group_by', '');
      else if (value) q.set('group_by', value);
    },
  };
}

const filterInput = (pairs) =>
  el('input', {
    name: 'filter',
    value: formatPairs(pairs, '&'),
    placeholder: 'experiment=1&env=POCanon16-v0&param.agent.cost_limit=5',
  });

/** Lists the metrics of the filter in `form.elements.filter` into `metricSelect`, now and
 * whenever the filter changes: another filter may hold other series. */
function followFilterMetrics(form, metricSelect, chosen, preferred, problem, signal) {
  const list = async () => {
    try {
      await listMetrics(
        metricSelect,
        parsePairs(form.elements.filter.value),
        chosen,
        preferred,
        signal,
      );
    } catch (e) {
      if (!signal.aborted) showProblem(problem, `Could not list the metrics: ${e.message}`);
    }
  };
  form.elements.filter.addEventListener('change', list);
  return list();
}

async function compareView(root, query, signal) {
  query.delete('format');
  const filter = [...query].filter(([k]) => !CHART_KEYS.includes(k));
  const metric = query.get('metric') ?? '';
  const problem = problemLine();
  const groupBy = groupByFields(query);
  const metricSelect = select('metric', [['', 'loading…']], '');
  const form = el(
    'form',
    { class: 'filter', id: 'compare' },
    field('Filter', filterInput(filter), { class: 'wide' }),
    groupBy.inputs,
    field('Metric', metricSelect),
    field('or type one', el('input', { name: 'metric_text', placeholder: 'loss/q' })),
    field(
      'x axis',
      select(
        'x',
        ['step', 'index', 'wall_time', 'episode'].map((v) => [v, v]),
        query.get('x') ?? 'step',
      ),
    ),
    field(
      'Band',
      select(
        'band',
        [
          ['std', 'mean ± std'],
          ['minmax', 'min to max'],
          ['none', 'none'],
        ],
        query.get('band') ?? 'std',
      ),
    ),
    field(
      'Smoothing',
      el('input', {
        name: 'smooth',
        type: 'number',
        min: 0,
        max: 0.99,
        step: 0.01,
        value: query.get('smooth') ?? 0,
        title: 'EMA weight of the previous value; 0: none',
      }),
    ),
    el(
      'label',
      { class: 'check' },
      el('input', { type: 'checkbox', name: 'log_y', checked: query.get('log_y') === 'true' }),
      'log y',
    ),
    el(
      'label',
      { class: 'check' },
      el('input', { type: 'checkbox', name: 'log_x', checked: query.get('log_x') === 'true' }),
      'log x',
    ),
    el('div', { class: 'buttons' }, el('button', { type: 'submit' }, 'Show')),
    problem,
  );
  const f = form.elements;

  form.addEventListener('submit', (event) => {
    event.preventDefault();
    let next;
    try {
      next = new URLSearchParams(parsePairs(f.filter.value));
    } catch (e) {
      showProblem(problem, e.message);
      return;
    }
    groupBy.apply(next);
    const chosen = f.metric_text.value.trim() || metricSelect.value;
    if (!chosen) {
      showProblem(problem, 'Choose a metric.');
      return;
    }
    next.set('metric', chosen);
    next.set('x', f.x.value);
    next.set('band', f.band.value);
    if (Number(f.smooth.value) > 0) next.set('smooth', f.smooth.value);
    if (f.log_y.checked) next.set('log_y', 'true');
    if (f.log_x.checked) next.set('log_x', 'true');
    go('compare', next);
  });

  root.append(el('h1', {}, 'Compare'), form);
  const metrics = followFilterMetrics(form, metricSelect, metric, ['test/return'], problem, signal);
  if (!metric) {
    root.append(el('p', { class: 'empty' }, 'Choose a metric and press Show.'));
    await metrics;
    return;
  }
  const filterQuery = new URLSearchParams(filter);
  const wants = (type, change) =>
    type === 'points' && change.names?.includes(metric) && concerns(filterQuery, change);
  const chart = liveChart(query, { id: 'chart', height: 420, yLabel: metric }, signal, wants);
  root.append(
    chart.figure,
    el(
      'p',
      { class: 'hint' },
      'Drag or scroll to zoom, shift-drag to pan, double-click to zoom out, click a group to hide it.',
    ),
    downloads('/api/chart', query, 'chart', ['svg', 'tex', 'csv']),
  );
  await Promise.all([chart.drawn, metrics]);
}

async function gridView(root, query, signal) {
  const filter = [...query].filter(([k]) => k !== 'metric');
  const metric = query.get('metric') ?? '';
  const problem = problemLine();
  const picker = specPicker(metric);
  const form = el(
    'form',
    { class: 'filter', id: 'grid-form' },
    field('Filter', filterInput(filter), { class: 'wide' }),
    picker.inputs,
    el('div', { class: 'buttons' }, el('button', { type: 'submit' }, 'Show')),
    problem,
  );
  form.addEventListener('submit', (event) => {
    event.preventDefault();
    let next;
    try {
      next = new URLSearchParams(parsePairs(form.elements.filter.value));
    } catch (e) {
      showProblem(problem, e.message);
      return;
    }
    const spec = picker.spec();
    if (!spec) {
      showProblem(problem, 'Choose a metric.');
      return;
    }
    next.set('metric', spec);
    go('grid', next);
  });
  root.append(el('h1', {}, 'Grid: settings against a result'), form);
  const metrics = followFilterMetrics(
    form,
    picker.select,
    picker.series,
    PREFERRED_RESULTS,
    problem,
    signal,
  );
  if (!metric) {
    root.append(el('p', { class: 'empty' }, 'Choose a metric and press Show.'));
    await metrics;
    return;
  }

  const status = el('p', { class: 'status' });
  const refreshProblem = problemLine();
  const drawing = el('figure', { class: 'parallel' });
  root.append(status, refreshProblem, drawing);
  const request = new URLSearchParams(filter);
  request.set('column', metric);
  request.set('limit', MAX_PAGE);
  const show = async () => {
    const page = await api(`/api/executions?${request}`, signal);
    const paths = varyingSettings(page.items);
    const without = page.items.filter((x) => x.metrics?.[metric] == null).length;
    status.textContent = [
      page.total > page.items.length
        ? `The last ${page.items.length} of ${page.total} executions`
        : plural(page.total, 'execution'),
      without && `${without} without ${metric} (grey)`,
      'a line per execution, coloured by its figure; click one to open it',
    ]
      .filter(Boolean)
      .join(' · ');
    drawing.replaceChildren(
      paths.length
        ? parallelCoordinates(page.items, paths, metric)
        : el('p', { class: 'empty' }, 'These executions share every setting: no grid to draw.'),
    );
  };
  const { series } = parseSpec(metric);
  const filterQuery = new URLSearchParams(filter);
  const wants = (type, change) =>
    concerns(filterQuery, change) && (type === 'job' || change.names?.includes(series));
  await Promise.all([follow(signal, wants, show, refreshProblem), metrics]);
}

async function tablesView(root, query, signal) {
  query.delete('format');
  const isBaseline = (k) => k.startsWith('baseline.');
  const filter = [...query].filter(([k]) => k !== 'group_by' && !isBaseline(k));
  const baseline = [...query].filter(([k]) => isBaseline(k));
  const problem = problemLine();
  const groupBy = groupByFields(query);
  const form = el(
    'form',
    { class: 'filter', id: 'table-form' },
    field('Filter', filterInput(filter), { class: 'wide' }),
    groupBy.inputs,
    field(
      'Baseline',
      el('input', {
        name: 'baseline',
        value: formatPairs(baseline, ' '),
        placeholder: 'baseline.agent.cost_limit=null',
      }),
      { class: 'wide' },
    ),
    el('div', { class: 'buttons' }, el('button', { type: 'submit' }, 'Show')),
    problem,
  );
  form.addEventListener('submit', (event) => {
    event.preventDefault();
    const next = new URLSearchParams();
    try {
      for (const [k, v] of parsePairs(form.elements.filter.value)) next.append(k, v);
      groupBy.apply(next);
      for (const [k, v] of parsePairs(form.elements.baseline.value)) {
        if (!isBaseline(k)) throw new Error(`\`${k}\`: baselines read baseline.PATH=VALUE`);
        next.append(k, v);
      }
    } catch (e) {
      showProblem(problem, e.message);
      return;
    }
    go('tables', next);
  });
  const refreshProblem = problemLine();
  const results = el('div', { id: 'results' });
  root.append(el('h1', {}, 'Tables'), form, refreshProblem, results);

  const show = async () => {
    const table = await api(`/api/table?${query}`, signal);
    results.replaceChildren(
      el('p', { class: 'status' }, plural(table.rows.length, 'group')),
      summaryTable(table),
      downloads('/api/table', query, 'table', ['tex', 'csv']),
    );
  };
  const filterQuery = new URLSearchParams(filter);
  const wants = (type, change) => type === 'points' && concerns(filterQuery, change);
  await follow(signal, wants, show, refreshProblem);
}

/** The summary table: a row per group, mean ± std per column, relative to the baseline. */
function summaryTable(t) {
  const keyColumns = t.group_by.length ? t.group_by : ['group'];
  const cell = (c) => {
    if (c?.mean == null) return el('td', { class: 'num' }, '—');
    return el(
      'td',
      { class: 'num', title: `n = ${c.n}` },
      meanSpread(c.mean, c.std),
      c.relative != null &&
        el('span', { class: 'relative' }, ` (${percentFormat.format(c.relative)}%)`),
    );
  };
  return el(
    'table',
    { id: 'summary' },
    el(
      'thead',
      {},
      el(
        'tr',
        {},
        keyColumns.map((p) => el('th', {}, p)),
        el('th', { class: 'num' }, 'Executions'),
        t.columns.map((c) => el('th', { class: 'num', title: c.key }, c.label)),
      ),
    ),
    el(
      'tbody',
      {},
      t.rows.map((r) =>
        el(
          'tr',
          { class: r.baseline ? 'baseline' : null },
          keyColumns.map((p, i) =>
            el(
              'td',
              {},
              t.group_by.length ? settingText(r.key[p]) : 'all',
              i === 0 && r.baseline && el('span', { class: 'badge' }, 'baseline'),
            ),
          ),
          el('td', { class: 'num' }, r.executions),
          r.cells.map(cell),
        ),
      ),
    ),
  );
}

// ---- Routing

const VIEWS = new Map([
  ['experiments', experimentsView],
  ['executions', executionsView],
  ['compare', compareView],
  ['grid', gridView],
  ['tables', tablesView],
]);

let leaving; // aborts the shown view's fetches and its following of the stream

function route() {
  leaving?.abort();
  leaving = new AbortController();
  const { signal } = leaving;
  const hash = location.hash.replace(/^#/, '');
  const at = hash.indexOf('?');
  const parts = (at < 0 ? hash : hash.slice(0, at)).split('/').filter(Boolean);
  const query = new URLSearchParams(at < 0 ? '' : hash.slice(at + 1));
  const name = parts[0] ?? 'experiments';
  const root = document.getElementById('view');
  let render;
  if (parts.length === 2 && name === 'executions') {
    render = () => executionView(root, parts[1], signal);
  } else if (parts.length <= 1 && VIEWS.has(name)) {
    render = () => VIEWS.get(name)(root, query, signal);
  } else {
    render = () => Promise.reject(new Error(`No page at #${hash}.`));
  }
  for (const link of document.querySelectorAll('nav a[data-view]')) {
    if (link.dataset.view === name) link.setAttribute('aria-current', 'page');
    else link.removeAttribute('aria-current');
  }
  root.replaceChildren();
  root.setAttribute('aria-busy', 'true');
  render()
    .catch((e) => {
      if (signal.aborted) return;
      if (e instanceof SignInNeeded) signIn(e);
      else root.append(el('p', { class: 'error', role: 'alert' }, e.message));
    })
    .finally(() => {
      if (!signal.aborted) root.setAttribute('aria-busy', 'false');
    });
}

/** Loads the server's vocabulary, then shows the view the address names. */
async function start() {
  showSignOut();
  try {
    const words = await api('/api/vocabulary');
    JOB_STATES = words.job_states;
    EXECUTION_STATES = words.execution_states;
    SORT_COLUMNS = words.sort_keys;
    DETAIL_METRICS = words.overview;
  } catch (e) {
    if (e instanceof SignInNeeded) {
      signIn(e);
      return;
    }
    const root = document.getElementById('view');
    root.replaceChildren(el('p', { class: 'error', role: 'alert' }, e.message));
    root.setAttribute('aria-busy', 'false');
    return;
  }
  route();
}

window.addEventListener('hashchange', () => {
  // Before the vocabulary is in (or while the sign-in form waits), start() routes.
  if (JOB_STATES) route();
});
document.getElementById('sign-out').addEventListener('click', signOut);
start();
