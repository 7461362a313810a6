// @ts-check
// The demo page (index.html): a gallery of committed examples, two frame
// slots (file picker, drag-and-drop, boxes drawn with the mouse), a prompt,
// Run / Cancel / Try again, and the <ego-pm> widget as model and viewer.

const $ = (/** @type {string} */ id) => /** @type {any} */ (document.getElementById(id));
const model = $('model');
// ?renderer=webgpu|webgl2|2d picks the viewer's renderer (default: the first that starts)
const renderer = new URLSearchParams(location.search).get('renderer');
if (renderer) model.setAttribute('renderer', renderer);
/** @type {(Blob | null)[]} */
const frames = [null, null];
/** @type {number[][][]} */
const boxes = [[], []];
/** @type {(ImageBitmap | null)[]} */
const bitmaps = [null, null];
const canvases = /** @type {HTMLCanvasElement[]} */ ([...document.querySelectorAll('canvas.frame')]);

function say(/** @type {string} */ m) {
  $('message').textContent = m;
}

function drawSlot(/** @type {number} */ i, /** @type {number[] | null} */ live = null) {
  const c = canvases[i];
  const g = /** @type {CanvasRenderingContext2D} */ (c.getContext('2d'));
  g.imageSmoothingEnabled = false;
  g.fillStyle = '#222';
  g.fillRect(0, 0, c.width, c.height);
  if (bitmaps[i]) g.drawImage(/** @type {ImageBitmap} */ (bitmaps[i]), 0, 0, c.width, c.height);
  g.lineWidth = 2;
  for (const b of live ? [...boxes[i], live] : boxes[i]) {
    g.strokeStyle = '#00e5ff';
    g.strokeRect(b[0] * c.width, b[1] * c.height, (b[2] - b[0]) * c.width, (b[3] - b[1]) * c.height);
  }
}

async function setFrame(/** @type {number} */ i, /** @type {Blob} */ blob, keepBoxes = false) {
  frames[i] = blob;
  if (!keepBoxes) boxes[i] = [];
  try {
    bitmaps[i] = await createImageBitmap(blob);
  } catch {
    bitmaps[i] = null; // the model will say what is wrong with it
  }
  drawSlot(i);
}

for (const i of [0, 1]) {
  $(`file${i}`).addEventListener('change', (/** @type {any} */ e) => {
    const f = e.target.files?.[0];
    if (f) setFrame(i, f);
  });
  // boxes with the mouse
  const c = canvases[i];
  /** @type {number[] | null} */
  let start = null;
  const pos = (/** @type {PointerEvent} */ e) => {
    const r = c.getBoundingClientRect();
    return [Math.min(Math.max((e.clientX - r.left) / r.width, 0), 1), Math.min(Math.max((e.clientY - r.top) / r.height, 0), 1)];
  };
  const rect = (/** @type {number[]} */ a, /** @type {number[]} */ b) =>
    [Math.min(a[0], b[0]), Math.min(a[1], b[1]), Math.max(a[0], b[0]), Math.max(a[1], b[1])];
  c.addEventListener('pointerdown', (e) => {
    if (!frames[i]) return say('choose a frame first, then draw its hand box on it');
    start = pos(e);
    c.setPointerCapture(e.pointerId);
  });
  c.addEventListener('pointermove', (e) => start && drawSlot(i, rect(start, pos(e))));
  c.addEventListener('pointerup', (e) => {
    if (!start) return;
    const b = rect(start, pos(e));
    start = null;
    if ((b[2] - b[0]) * (b[3] - b[1]) < 1e-4) return drawSlot(i);
    if (boxes[i].length === 2) boxes[i].shift();
    boxes[i].push(b.map((v) => Math.round(v * 1e4) / 1e4));
    drawSlot(i);
  });
}

const drop = $('drop');
drop.addEventListener('dragover', (/** @type {DragEvent} */ e) => { e.preventDefault(); drop.classList.add('over'); });
drop.addEventListener('dragleave', () => drop.classList.remove('over'));
drop.addEventListener('drop', (/** @type {DragEvent} */ e) => {
  e.preventDefault();
  drop.classList.remove('over');
  const files = [...(e.dataTransfer?.files ?? [])];
  if (files.length !== 2) return say(`drop exactly two files (previous, then last frame); got ${files.length}`);
  say('');
  files.sort((a, b) => a.name.localeCompare(b.name)).forEach((f, i) => setFrame(i, f));
});
for (const c of canvases) {
  c.addEventListener('dragover', (e) => e.preventDefault());
  c.addEventListener('drop', (e) => {
    e.preventDefault();
    const f = e.dataTransfer?.files?.[0];
    if (f) setFrame(Number(c.dataset.index), f);
  });
}
$('clear').addEventListener('click', () => { boxes[0] = []; boxes[1] = []; drawSlot(0); drawSlot(1); });

function setBusy(/** @type {boolean} */ busy) {
  $('run').disabled = busy;
  $('cancel').disabled = !busy;
  $('again').disabled = busy || !frames[0];
  $('futures').disabled = busy || !frames[0];
}

async function run() {
  say('');
  if (!frames[0] || !frames[1]) return say('choose two frames: the previous and the last (or click an example)');
  const nb = boxes.map((b) => b.length);
  if ((nb[0] === 0) !== (nb[1] === 0)) return say('draw hand boxes on both frames or on neither');
  model.setAttribute('seed', String(Number($('seed').value) >>> 0));
  setBusy(true);
  try {
    await model.predict({ frames: [frames[0], frames[1]], prompt: $('prompt').value, boxes: nb[0] ? boxes : null });
  } catch (err) {
    say(/** @type {any} */ (err).kind === 'cancelled' ? 'cancelled' : /** @type {any} */ (err).message);
  } finally {
    setBusy(false);
  }
}

$('run').addEventListener('click', () => {
  if (model.running) return say('a prediction is running; press Cancel or wait for it');
  run();
});
$('cancel').addEventListener('click', () => model.cancel());
$('again').addEventListener('click', () => {
  $('seed').value = String((Number($('seed').value) >>> 0) + 1);
  run();
});
// k = 4 futures of the same input (seeds from the seed box on), side by side with their spread
$('futures').addEventListener('click', async () => {
  say('');
  if (!frames[0] || !frames[1]) return say('choose two frames first');
  const nb = boxes.map((b) => b.length);
  model.setAttribute('seed', String(Number($('seed').value) >>> 0));
  setBusy(true);
  try {
    await model.futures(4, { frames: [frames[0], frames[1]], prompt: $('prompt').value, boxes: nb[0] ? boxes : null });
  } catch (err) {
    say(/** @type {any} */ (err).kind === 'cancelled' ? 'cancelled' : /** @type {any} */ (err).message);
  } finally {
    setBusy(false);
  }
});

// the gallery of committed test-split examples, a row a domain (Meta-World's robot arm, the human hands)
const DOMAINS = /** @type {Record<string, string>} */ ({ metaworld: 'Meta-World (robot arm)', 'ego-hand': 'Ego-hand (human hands, head camera)' });
const EX = new URL('assets/examples/', document.baseURI);
fetch(new URL('examples.json', EX))
  .then((r) => r.json())
  .then((/** @type {any} */ list) => {
    /** @type {Record<string, HTMLElement>} */
    const rows = {};
    for (const ex of list.examples) {
      const domain = ex.domain ?? 'metaworld';
      if (!rows[domain]) {
        const row = document.createElement('div');
        row.className = 'domain';
        row.dataset.domain = domain;
        const label = document.createElement('span');
        label.className = 'domain-name';
        label.textContent = DOMAINS[domain] ?? domain;
        row.append(label);
        $('gallery').append(row);
        rows[domain] = row;
      }
      const b = document.createElement('button');
      b.title = `${ex.task}: ${ex.prompt}`;
      b.dataset.example = ex.id;
      b.innerHTML = `<img alt="${ex.task}" src="${new URL(ex.frames[1], EX)}"><span>${ex.task}</span>`;
      b.addEventListener('click', async () => {
        const blobs = await Promise.all(ex.frames.map((/** @type {string} */ f) => fetch(new URL(f, EX)).then((r) => r.blob())));
        await Promise.all(blobs.map((bl, i) => setFrame(i, bl)));
        // every hand's box where the example has them (two hands, two tracks), else the first
        for (const i of [0, 1]) boxes[i] = (ex.hands?.[i] ?? [ex.boxes[i]]).map((/** @type {number[]} */ bx) => bx.slice());
        drawSlot(0); drawSlot(1);
        $('prompt').value = ex.prompt;
        $('truth').textContent = `ground truth (t = 2, t = 3): ${ex.truth.narration.join(' / ')}`;
        run();
      });
      rows[domain].append(b);
    }
  })
  .catch(() => say('the example gallery did not load (assets/examples/examples.json)'));
drawSlot(0); drawSlot(1);
