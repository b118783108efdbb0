// polab's web page: hash-routed views over the REST API under /api. No build step and no
// framework. Every element is made with createElement and every text goes in as a text node, so
// nothing the API returns is ever parsed as HTML.

const PAGE_SIZE = 50;
const POLL_MS = 3000;
// The server's words (GET /api/vocabulary, loaded before the first view): job and execution
// states, the keys executions sort by, and the metrics an execution's page charts first.
let JOB_STATES;
let EXECUTION_STATES;
let SORT_COLUMNS;
let DETAIL_METRICS;
// The filter keys with a field of their own in the executions form; any other key (param.PATH,
// id) goes in its free text field.
const FILTER_FIELDS = ['experiment', 'env', 'encoder', 'state', 'tag'];
const PAGING_KEYS = ['sort', 'limit', 'offset'];
// The chart's own keys: the rest of a compare query is the executions filter.
const CHART_KEYS = ['metric', 'x', 'group_by', 'band', 'smooth', 'log_x', 'log_y', 'format'];
// Settings shown in columns of their own (or not at all), left out of the settings column.
const OWN_COLUMN_PATHS = ['seed', 'env', 'agent.encoder.kind'];

// ---- DOM and formatting helpers

/** An element with attributes (`on...` are listeners, `true` a bare attribute) and children. */
function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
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
const percentFormat = new Intl.NumberFormat('en', {
  maximumFractionDigits: 1,
  signDisplay: 'exceptZero',
});
const plural = (n, word) => `${n} ${word}${n === 1 ? '' : 's'}`;

/** A setting's value as the filters take it: JSON, strings bare. */
const settingValue = (v) => (typeof v === 'string' ? v : JSON.stringify(v));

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

/** Free text of `KEY=VALUE` pairs, separated by spaces or `&`, as query pairs. */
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
    if (at <= 0) throw new Error(`\`${token}\` is not of the form KEY=VALUE`);
    pairs.push([decode(token.slice(0, at)), decode(token.slice(at + 1))]);
  }
  return pairs;
}

const formatPairs = (pairs, separator) => pairs.map(([k, v]) => `${k}=${v}`).join(separator);

// ---- API

/** `text` as JSON, or undefined when it is none. */
function parseJson(text) {
  try {
    return JSON.parse(text);
  } catch {
    return undefined;
  }
}

/** GETs JSON from the API; a failure throws the server's `error` text. */
async function api(path, signal) {
  const response = await fetch(path, { signal, headers: { Accept: 'application/json' } });
  const body = parseJson(await response.text());
  if (!response.ok) {
    throw new Error(body?.error ?? `${path}: ${response.status} ${response.statusText}`);
  }
  if (body === undefined) throw new Error(`${path} did not answer JSON`);
  return body;
}

/** Why a URL fails: an image that does not load tells nothing, so ask again for the text. */
async function failure(url) {
  try {
    const response = await fetch(url);
    if (response.ok) return 'the browser could not show the image';
    const text = await response.text();
    return parseJson(text)?.error ?? (text || `${response.status} ${response.statusText}`);
  } catch (e) {
    return e.message;
  }
}

/** A chart: one <img> of the server's SVG, replaced by the reason when it fails. */
function chart(url, caption, attrs = {}) {
  const problem = el('p', { class: 'error', hidden: true });
  const img = el('img', {
    ...attrs,
    src: url,
    alt: caption ?? 'chart',
    onerror: async () => {
      img.hidden = true;
      problem.textContent = `No chart: ${await failure(url)}`;
      problem.hidden = false;
    },
  });
  return el('figure', { class: 'chart' }, caption && el('figcaption', {}, caption), img, problem);
}

/** Download links for `base?query&format=F`, marked `data-format=F`. */
function downloads(base, query, name, formats) {
  return el(
    'p',
    { class: 'downloads' },
    'Download: ',
    formats.map((format) => {
      const q = new URLSearchParams(query);
      q.set('format', format);
      return el(
        'a',
        { href: `${base}?${q}`, download: `${name}.${format}`, dataset: { format } },
        format.toUpperCase(),
      );
    }),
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

// ---- Views: each gets the view's element, the hash query and a signal that aborts when the
// page leaves the view (fetches and polling stop with it).

async function experimentsView(root, _query, signal) {
  const status = el('p', { class: 'status' });
  const rows = el('tbody');
  root.append(
    el('h1', {}, 'Experiments'),
    status,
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
  // The next request goes out a while after the last answer, so slow answers never pile up.
  let timer;
  signal.addEventListener('abort', () => clearTimeout(timer));
  const poll = async () => {
    try {
      const experiments = await api('/api/experiments', signal);
      rows.replaceChildren(...experiments.map(experimentRow));
      status.classList.remove('error');
      status.textContent = experiments.length
        ? `${plural(experiments.length, 'experiment')} · updated ${time(Date.now())}`
        : 'No experiments yet: submit one with "polab submit".';
    } catch (e) {
      if (signal.aborted) return;
      status.classList.add('error');
      status.textContent = `Could not load the experiments (retrying): ${e.message}`;
    }
    if (!signal.aborted) timer = setTimeout(poll, POLL_MS);
  };
  await poll();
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
    ),
  );
}

async function executionsView(root, query, signal) {
  const limit = Number(query.get('limit')) || PAGE_SIZE;
  const offset = Number(query.get('offset')) || 0;
  const sort = query.get('sort') ?? '-id';
  const extra = [...query].filter(([k]) => !FILTER_FIELDS.includes(k) && !PAGING_KEYS.includes(k));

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
      'Settings',
      el('input', {
        name: 'params',
        value: formatPairs(extra, ' '),
        placeholder: 'param.agent.cost_limit=5 param.agent.encoder.kind=gru',
      }),
      { class: 'wide' },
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
    // A new filter starts at the first page, in the same order.
    for (const k of ['sort', 'limit']) if (query.has(k)) next.set(k, query.get(k));
    go('executions', next);
  });
  root.append(el('h1', {}, 'Executions'), form);

  const request = new URLSearchParams(query);
  request.set('limit', limit);
  const page = await api(`/api/executions?${request}`, signal);
  root.append(el('p', { class: 'status', id: 'total' }, plural(page.total, 'execution')));
  if (!page.items.length) {
    root.append(el('p', { class: 'empty' }, 'No execution matches this filter.'));
    return;
  }

  // A link to the same list with one change, from the first page.
  const linkWith = (changes) => {
    const q = new URLSearchParams(query);
    q.delete('offset');
    for (const [k, v] of Object.entries(changes)) q.set(k, v);
    return hashFor('executions', q);
  };
  const header = (key, label) => {
    if (!SORT_COLUMNS.includes(key)) return el('th', {}, label);
    const direction = sort === key ? 'ascending' : sort === `-${key}` ? 'descending' : null;
    return el(
      'th',
      { 'aria-sort': direction },
      el(
        'a',
        { href: linkWith({ sort: sort === key ? `-${key}` : key }), title: `sort by ${label}` },
        label,
        direction && (direction === 'ascending' ? ' ▲' : ' ▼'),
      ),
    );
  };
  const columns = [
    ['id', 'ID'],
    ['experiment_id', 'Exp.'],
    ['state', 'State'],
    ['env', 'Env'],
    ['encoder', 'Encoder'],
    ['seed', 'Seed'],
    ['params', 'Settings'],
    ['attempt', 'Attempt'],
    ['worker', 'Worker'],
    ['started_at', 'Started'],
    ['ended_at', 'Ended'],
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
  root.append(
    el(
      'table',
      { id: 'executions' },
      el(
        'thead',
        {},
        el(
          'tr',
          {},
          columns.map(([key, label]) => header(key, label)),
        ),
      ),
      el(
        'tbody',
        {},
        page.items.map((x) =>
          el(
            'tr',
            {},
            columns.map(([key]) =>
              el(
                'td',
                { dataset: { col: key }, class: numeric.includes(key) ? 'num' : null },
                cell(x, key),
              ),
            ),
          ),
        ),
      ),
    ),
  );

  const pageLink = (rel, label, to, enabled) => {
    if (!enabled) return el('span', { class: 'disabled' }, label);
    const q = new URLSearchParams(query);
    if (to > 0) q.set('offset', to);
    else q.delete('offset');
    return el('a', { href: hashFor('executions', q), rel }, label);
  };
  root.append(
    el(
      'p',
      { class: 'pager' },
      pageLink('prev', '← Prev', Math.max(0, offset - limit), offset > 0),
      ` ${offset + 1}–${offset + page.items.length} of ${page.total} `,
      pageLink('next', 'Next →', offset + limit, offset + limit < page.total),
    ),
  );
}

/** An execution's settings (but the seed, env and encoder) as links that filter by them. */
function settings(params, link) {
  return Object.entries(params)
    .filter(([path]) => !OWN_COLUMN_PATHS.includes(path))
    .map(([path, value]) =>
      el(
        'a',
        { class: 'setting', href: link(path, JSON.stringify(value)), title: 'filter by this' },
        `${path}=${settingValue(value)}`,
      ),
    );
}

async function executionView(root, id, signal) {
  const x = await api(`/api/executions/${encodeURIComponent(id)}`, signal);
  const params = settings(x.params, (path, v) => hashFor('executions', { [`param.${path}`]: v }));
  const chartUrl = (metric) =>
    `/api/chart?${new URLSearchParams({ id: x.id, metric, x: 'step', group_by: '', band: 'none' })}`;
  const fields = [
    [
      'Experiment',
      el('a', { href: hashFor('executions', { experiment: x.experiment_id }) }, x.experiment_id),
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
  ].filter(Boolean);

  const names = x.series.map((s) => s.name);
  const charts = el(
    'div',
    { class: 'charts' },
    DETAIL_METRICS.filter((m) => names.includes(m)).map((m) => chart(chartUrl(m), m)),
  );
  const shown = new Set(DETAIL_METRICS);
  const add = select(
    'add',
    [['', 'Add a chart…'], ...names.filter((n) => !shown.has(n)).map((n) => [n, n])],
    '',
  );
  add.addEventListener('change', () => {
    if (!add.value) return;
    charts.append(chart(chartUrl(add.value), add.value));
    add.selectedOptions[0].remove();
    add.value = '';
  });

  root.append(
    el('h1', {}, `Execution ${x.id}`),
    el(
      'table',
      { class: 'fields' },
      el(
        'tbody',
        {},
        fields.map(([k, v]) => el('tr', {}, el('th', {}, k), el('td', {}, v))),
      ),
    ),
    el('h2', {}, 'Charts'),
    charts,
    names.length ? el('p', {}, add) : el('p', { class: 'empty' }, 'No metrics yet.'),
    el('h2', {}, 'Series'),
    el(
      'table',
      { id: 'series' },
      el('thead', {}, el('tr', {}, el('th', {}, 'Series'), el('th', { class: 'num' }, 'Points'))),
      el(
        'tbody',
        {},
        x.series.map((s) =>
          el('tr', {}, el('td', {}, s.name), el('td', { class: 'num' }, s.points)),
        ),
      ),
    ),
    el('h2', {}, 'Resolved configuration'),
    el('pre', { class: 'config' }, JSON.stringify(x.config, null, 2)),
  );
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

  // The metric list follows the filter: another filter may hold other series.
  const listMetrics = async () => {
    let names;
    try {
      names = await api(`/api/metrics?${new URLSearchParams(parsePairs(f.filter.value))}`, signal);
    } catch (e) {
      if (signal.aborted) return;
      names = [];
      showProblem(problem, `Could not list the metrics: ${e.message}`);
    }
    const chosen =
      metricSelect.value || metric || (names.includes('test/return') ? 'test/return' : '');
    const choices = [...new Set([...names, chosen].filter(Boolean))].sort();
    metricSelect.replaceChildren(...options([['', '—'], ...choices.map((n) => [n, n])], chosen));
  };
  f.filter.addEventListener('change', listMetrics);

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
  if (metric) {
    root.append(
      chart(`/api/chart?${query}`, null, { id: 'chart' }),
      downloads('/api/chart', query, 'chart', ['svg', 'tex', 'csv']),
    );
  } else {
    root.append(el('p', { class: 'empty' }, 'Choose a metric and press Show.'));
  }
  await listMetrics();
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
  root.append(el('h1', {}, 'Tables'), form);

  const table = await api(`/api/table?${query}`, signal);
  root.append(
    el('p', { class: 'status' }, plural(table.rows.length, 'group')),
    summaryTable(table),
    downloads('/api/table', query, 'table', ['tex', 'csv']),
  );
}

/** The summary table: a row per group, mean ± std per column, relative to the baseline. */
function summaryTable(t) {
  const keyColumns = t.group_by.length ? t.group_by : ['group'];
  const cell = (c) => {
    if (c?.mean == null) return el('td', { class: 'num' }, '—');
    return el(
      'td',
      { class: 'num', title: `n = ${c.n}` },
      num(c.mean),
      c.std != null && ` ± ${num(c.std)}`,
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
              t.group_by.length ? settingValue(r.key[p]) : 'all',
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
  ['tables', tablesView],
]);

let leaving; // aborts the shown view's fetches and polling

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
      if (!signal.aborted) root.append(el('p', { class: 'error', role: 'alert' }, e.message));
    })
    .finally(() => {
      if (!signal.aborted) root.setAttribute('aria-busy', 'false');
    });
}

/** Loads the server's vocabulary, then shows the view the address names. */
async function start() {
  try {
    const words = await api('/api/vocabulary');
    JOB_STATES = words.job_states;
    EXECUTION_STATES = words.execution_states;
    SORT_COLUMNS = words.sort_keys;
    DETAIL_METRICS = words.overview;
  } catch (e) {
    const root = document.getElementById('view');
    root.replaceChildren(el('p', { class: 'error', role: 'alert' }, e.message));
    return;
  }
  window.addEventListener('hashchange', route);
  route();
}

start();
