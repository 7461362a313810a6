// @ts-check
// <ego-pm>: the Ego-PM widget. One script tag embeds it:
//   <script type="module" src="…/web/ego-pm.js"></script>
//   <ego-pm controls></ego-pm>
// Attributes: model (URL of a model manifest; default ../assets/model.json
// next to this script), steps, seed, controls (show file pickers, prompt,
// Run / Cancel / Try again), renderer (webgpu, webgl2 or 2d; default: the
// first of them that starts, see web/viewer.js). Methods: predict({frames, prompt, boxes?, states?, actions?}),
// cancel(), tryAgain() (the next seed), futures(k = 4) (k samples of the last
// input side by side with their per-pixel spread), reimagine(actions) (the
// last prediction drawn again under other boxes; dragging a predicted box in
// the viewer, or drawing the hand's path on its input frame, does this while
// the pointer moves), reset() (back to the model's
// own prediction), dream(k = 12) (a rollout of k states in a filmstrip) and
// exportFiles() (the shown prediction's GIF, PNG strip and JSON). Events (CustomEvent,
// detail = the worker's message, see web/protocol.js): progress, load,
// action, step, prediction, error, cancelled; futures ({seeds, frames,
// spread, size}); reset. The model runs in a Web Worker (web/worker.js).
import { MAX_PIXELS } from './protocol.js';
import { Viewer } from './viewer.js';

/** @typedef {import('./protocol.js').Response} Response */
/** @typedef {import('./protocol.js').FrameInput} FrameInput */
/** @typedef {Blob | ImageBitmap | HTMLImageElement | HTMLCanvasElement | ImageData} FrameSource */

const HERE = new URL('.', import.meta.url);

/** An error the widget reports with a kind, like the worker's. */
export class EgoPmError extends Error {
  /** @param {string} kind @param {string} message */
  constructor(kind, message) {
    super(message);
    this.kind = kind;
  }
}

/** @param {FrameSource} src @param {string} name @returns {Promise<FrameInput>} */
export async function frameInput(src, name) {
  if (src instanceof Blob) {
    const n = /** @type {File} */ (src).name || name;
    return { kind: 'encoded', name: n, bytes: new Uint8Array(await src.arrayBuffer()) };
  }
  if (typeof ImageData !== 'undefined' && src instanceof ImageData) {
    return { kind: 'rgba', name, width: src.width, height: src.height, data: new Uint8Array(src.data) };
  }
  let w = 0, h = 0;
  if (typeof HTMLImageElement !== 'undefined' && src instanceof HTMLImageElement) {
    if (!src.complete) await src.decode();
    w = src.naturalWidth; h = src.naturalHeight;
  } else if ((typeof ImageBitmap !== 'undefined' && src instanceof ImageBitmap) ||
             (typeof HTMLCanvasElement !== 'undefined' && src instanceof HTMLCanvasElement)) {
    w = src.width; h = src.height;
  } else {
    throw new EgoPmError('input', `${name}: give a File/Blob, ImageBitmap, HTMLImageElement, canvas or ImageData`);
  }
  if (!w || !h) throw new EgoPmError('input', `${name}: the image has no pixels (not loaded or broken)`);
  if (w * h > MAX_PIXELS) {
    throw new EgoPmError('input', `${name}: ${w}x${h} is ${(w * h / 1e6).toFixed(1)} megapixels; images over ${MAX_PIXELS / 1e6} megapixels are refused`);
  }
  const c = document.createElement('canvas');
  c.width = w; c.height = h;
  const g = /** @type {CanvasRenderingContext2D} */ (c.getContext('2d'));
  g.drawImage(src, 0, 0);
  const d = g.getImageData(0, 0, w, h);
  return { kind: 'rgba', name, width: w, height: h, data: new Uint8Array(d.data.buffer) };
}

const TEMPLATE = `
<link rel="stylesheet" href="${new URL('ego-pm.css', HERE)}">
<div class="egopm">
  <div class="status" part="status">starting…</div>
  <progress class="bar" max="1" value="0"></progress>
  <div class="viewer" part="viewer"></div>
  <p class="narration" part="narration"></p>
  <p class="timings" part="timings"></p>
  <p class="message" role="alert" part="message"></p>
  <p class="ood" role="status" part="ood" hidden></p>
  <div class="edit" part="edit" hidden>
    <span class="hint">drag a predicted box (yellow t=2, magenta t=3), or draw the hand's motion anywhere else on the input frame, to re-imagine the frames under that action</span>
    <button type="button" name="reset" disabled title="back to the model's own prediction">Reset</button>
    <label>dream on <input type="number" name="states" min="3" max="16" value="12"> states</label>
    <button type="button" name="dream">Dream on</button>
    <button type="button" name="gif">GIF</button>
    <button type="button" name="png">PNG strip</button>
    <button type="button" name="json">JSON</button>
  </div>
  <div class="strip" part="strip" hidden>
    <div class="player"><canvas class="big"></canvas>
      <div class="transport"><button type="button" name="play">Play</button>
        <input type="range" name="scrub" min="0" max="0" value="0" aria-label="state"><span class="at"></span></div></div>
    <div class="frames"></div>
  </div>
  <div class="futures" part="futures" hidden></div>
  <form class="controls" part="controls" hidden>
    <label>previous frame <input type="file" name="prev" accept="image/*"></label>
    <label>last frame <input type="file" name="last" accept="image/*"></label>
    <label class="prompt">prompt <input type="text" name="prompt" placeholder="e.g. push the puck to the goal"></label>
    <div class="buttons">
      <button type="submit" name="run">Run</button>
      <button type="button" name="cancel" disabled>Cancel</button>
      <button type="button" name="again" disabled title="new seed, same input">Try again</button>
      <button type="button" name="futures" disabled title="4 seeds side by side, and where they differ">Futures</button>
    </div>
  </form>
</div>`;

export class EgoPm extends HTMLElement {
  static observedAttributes = ['model', 'controls'];

  constructor() {
    super();
    const root = this.attachShadow({ mode: 'open' });
    root.innerHTML = TEMPLATE;
    /** @param {string} s */
    const q = (s) => /** @type {HTMLElement} */ (root.querySelector(s));
    this.ui = {
      status: q('.status'), bar: /** @type {HTMLProgressElement} */ (q('.bar')), narration: q('.narration'),
      timings: q('.timings'), message: q('.message'), form: /** @type {HTMLFormElement} */ (q('.controls')),
      futures: q('.futures'), edit: q('.edit'), strip: q('.strip'), viewer: () => q('.viewer'), ood: q('.ood'),
    };
    /** @param {string} n */
    this.editControl = (n) => /** @type {HTMLInputElement} */ (root.querySelector(`.edit [name=${n}]`));
    /** @param {string} n */
    this.stripControl = (n) => /** @type {HTMLInputElement} */ (root.querySelector(`.strip [name=${n}]`));
    /** the model's own prediction (what reset() shows) and the one shown now (its own, or re-imagined) @type {any} */
    this.base = null;
    /** @type {any} */
    this.shown = null;
    /** boxes acted with in place of the model's, per predicted state @type {(number[][] | null)[]} */
    this.edits = [];
    /** @type {{state: number, index: number, x: number, y: number, boxes: number[][]} | null} */
    this.drag = null;
    /** the hand's path being drawn on the input frame: where the pointer went down, there on the frame, the points so far
     * @type {{id: number, x: number, y: number, start: number[], points: number[][]} | null} */
    this.path = null;
    /** the request of the prediction `base` is (its input boxes: where a drawn motion starts) @type {any} */
    this.baseRequest = null;
    /** the actions waiting to be re-imagined while one runs (a drag coalesces to the latest) @type {any} */
    this.wantActions = null;
    this.reimagining = false;
    this.editGen = 0;
    /** re-imagined predictions shown (the drag's re-render count) */
    this.reimagined = 0;
    /** @type {Map<number, {resolve: (m: any) => void, reject: (e: any) => void}>} */
    this.exports = new Map();
    this.strip = { frames: /** @type {HTMLCanvasElement[]} */ ([]), at: 0, timer: /** @type {any} */ (null) };
    this.viewer = new Viewer(q('.viewer'), () => this.getAttribute('renderer'));
    /** @type {Worker | null} */
    this.worker = null;
    /** @type {import('./protocol.js').LoadResponse | null} */
    this.loaded = null;
    this.nextId = 1;
    /** the run in flight; a predict's `posted` once its request went to the worker, `cancel` if cancel() came before
     * @type {{id: number, resolve: (p: any) => void, reject: (e: any) => void, request: any, kind: string, gen: number, posted?: boolean, cancel?: boolean} | null} */
    this.running = null;
    /** @type {any} */
    this.lastRequest = null;
    /** @type {string | null} why the model did not load (Run reports it at once; reload() retries) */
    this.loadError = null;
    /** @type {Promise<void>} */
    this.ready = Promise.resolve();
    this.onSubmit = (/** @type {Event} */ e) => { e.preventDefault(); this.runFromControls(); };
    this.onCancel = () => this.cancel();
    this.onAgain = () => this.tryAgain();
    this.onFutures = () => { this.futures().catch(() => {}); };
    this.onPointer = (/** @type {PointerEvent} */ e) => this.pointer(e);
    this.onEdit = (/** @type {Event} */ e) => {
      const n = /** @type {HTMLElement} */ (e.target).getAttribute('name');
      if (n === 'reset') this.reset();
      else if (n === 'dream') this.dream(Number(this.editControl('states').value)).catch(() => {});
      else if (n === 'gif' || n === 'png' || n === 'json') this.download(n).catch(() => {});
      else if (n === 'play') this.play(!this.strip.timer);
    };
    this.onScrub = () => this.showState(Number(this.stripControl('scrub').value));
  }

  get modelUrl() {
    return new URL(this.getAttribute('model') || new URL('../assets/model.json', HERE).href, document.baseURI).href;
  }

  get steps() {
    const s = this.getAttribute('steps');
    return s === null ? null : Number(s);
  }

  get seed() {
    const s = this.getAttribute('seed');
    return s === null || s.trim() === '' ? 0 : Number(s); // not a whole number: predict() says so
  }

  set seed(v) {
    this.setAttribute('seed', String(v >>> 0));
  }

  connectedCallback() {
    const f = this.ui.form;
    f.hidden = !this.hasAttribute('controls');
    f.addEventListener('submit', this.onSubmit);
    f.elements.namedItem('cancel')?.addEventListener('click', this.onCancel);
    f.elements.namedItem('again')?.addEventListener('click', this.onAgain);
    f.elements.namedItem('futures')?.addEventListener('click', this.onFutures);
    for (const t of ['pointerdown', 'pointermove', 'pointerup', 'pointercancel', 'lostpointercapture']) this.ui.viewer().addEventListener(t, this.onPointer);
    this.ui.edit.addEventListener('click', this.onEdit);
    this.ui.strip.addEventListener('click', this.onEdit);
    this.stripControl('scrub').addEventListener('input', this.onScrub);
    this.startWorker();
  }

  disconnectedCallback() {
    const f = this.ui.form;
    f.removeEventListener('submit', this.onSubmit);
    f.elements.namedItem('cancel')?.removeEventListener('click', this.onCancel);
    f.elements.namedItem('again')?.removeEventListener('click', this.onAgain);
    f.elements.namedItem('futures')?.removeEventListener('click', this.onFutures);
    for (const t of ['pointerdown', 'pointermove', 'pointerup', 'pointercancel', 'lostpointercapture']) this.ui.viewer().removeEventListener(t, this.onPointer);
    this.ui.edit.removeEventListener('click', this.onEdit);
    this.ui.strip.removeEventListener('click', this.onEdit);
    this.stripControl('scrub').removeEventListener('input', this.onScrub);
    this.play(false);
    for (const x of this.exports.values()) x.reject(new EgoPmError('cancelled', 'the widget was removed from the page'));
    this.exports.clear();
    this.worker?.terminate();
    this.worker = null;
    if (this.running) this.running.reject(new EgoPmError('cancelled', 'the widget was removed from the page'));
    this.running = null;
  }

  /** @param {string} name @param {string | null} old @param {string | null} value */
  attributeChangedCallback(name, old, value) {
    if (name === 'controls') this.ui.form.hidden = value === null;
    if (name === 'model' && old !== value && this.worker) {
      this.worker.terminate();
      this.startWorker();
    }
  }

  startWorker() {
    this.loaded = null;
    this.loadError = null;
    this.workerDead = false;
    this.ready = new Promise((res, rej) => { this.resolveReady = res; this.rejectReady = rej; });
    this.ready.catch(() => {}); // a failed load is reported by the load error itself
    this.setStatus('downloading the model…');
    const url = new URL('worker.js', HERE);
    // a worker must come from the page's origin: from another one (with CORS), start it from a blob that imports it
    const w = url.origin === location.origin
      ? new Worker(url, { type: 'module' })
      : new Worker(URL.createObjectURL(new Blob([`import ${JSON.stringify(url.href)};`], { type: 'text/javascript' })), { type: 'module' });
    w.onmessage = (e) => this.onMessage(e.data);
    w.onerror = (e) => {
      // the worker died (failed to start, out of memory, a wasm trap): report it; the next Run starts a fresh one
      const started = !!this.loaded;
      this.workerDead = true;
      this.onMessage({ type: 'error', id: this.running?.id ?? null, kind: started ? 'model' : 'load',
                       message: `the model worker ${started ? 'stopped' : 'failed to start'}: ${e.message || 'see the console'}` });
    };
    w.postMessage({ type: 'load', manifest: this.modelUrl });
    this.worker = w;
  }

  /** @param {string} s */
  setStatus(s) {
    this.ui.status.textContent = s;
  }

  /** @param {string} kind @param {string} message */
  showError(kind, message) {
    this.ui.message.textContent = message;
    this.ui.message.dataset.kind = kind;
  }

  /** @param {string} type @param {any} detail */
  emit(type, detail) {
    this.dispatchEvent(new CustomEvent(type, { detail }));
  }

  /** @param {Response} m */
  onMessage(m) {
    const run = this.running;
    // a re-imagined prediction made stale by reset() or a new prediction is not shown
    const hidden = !!run && 'id' in m && m.id === run.id && run.kind === 'reimagine' && run.gen !== this.editGen;
    if (m.type === 'export' || (m.type === 'error' && m.id != null && this.exports.has(m.id))) {
      const x = /** @type {any} */ (this.exports.get(/** @type {number} */ (m.id)));
      this.exports.delete(/** @type {number} */ (m.id));
      if (m.type === 'export') x.resolve(m);
      else x.reject(Object.assign(new EgoPmError(m.kind, m.message), { reported: true }));
      this.emit(m.type, m);
      return;
    }
    if (hidden) {
      if (m.type === 'prediction' || m.type === 'error' || m.type === 'cancelled') this.finish(() => run.reject(new EgoPmError('cancelled', 'superseded')));
      return;
    }
    switch (m.type) {
      case 'progress':
        this.ui.bar.max = Math.max(m.total, 1);
        this.ui.bar.value = m.loaded;
        if (m.phase === 'download') this.setStatus(`downloading ${m.file}: ${(m.loaded / 1e6).toFixed(1)} / ${(m.total / 1e6).toFixed(1)} MB`);
        else this.setStatus(`denoising: step ${m.loaded} of ${m.total}`);
        break;
      case 'load':
        this.loaded = m;
        this.viewer.setResolution(m.resolution, !!m.stage2);
        this.setStatus(m.stage2 ? `model ready (${m.default_steps} denoising step${m.default_steps === 1 ? '' : 's'} a frame)` : 'model ready (boxes and narration; no frame model shipped)');
        this.resolveReady?.();
        break;
      // the viewer shows t=2 and t=3 (a rollout's later states go to its filmstrip once all are drawn); a
      // re-imagined prediction is shown whole when it is done, one draw (a drag asks for many in a row)
      case 'action':
        if (m.frame < 2 && run?.kind !== 'reimagine') this.viewer.action(m.frame, m.boxes);
        if (run?.kind !== 'reimagine') this.ui.narration.textContent = m.narration;
        break;
      case 'step':
        if (m.frame < 2 && run?.kind !== 'reimagine') this.viewer.step(m.frame, m.index, m.total, m.size, m.rgba);
        break;
      case 'prediction':
        this.show(m);
        this.ui.timings.textContent = `${timingText(m.timings_ms)} · drawn with ${this.viewer.backend ?? '…'}`;
        if (run?.kind === 'reimagine' && run.id === m.id) {
          this.reimagined++;
          this.setStatus(`re-imagined under the edited action (${m.timings_ms.total.toFixed(0)} ms)`);
        } else {
          if (run?.id === m.id) {
            this.base = m;
            this.baseRequest = run.request;
            this.edits = [];
            this.editGen++;
          }
          this.setStatus(m.notes.length ? `done (note: ${m.notes.join('; ')})` : 'done');
        }
        this.editControl('reset').disabled = !this.edits.some((e) => e);
        this.ui.edit.hidden = !m.frames;
        if (m.states.length > 2 && run?.id === m.id) this.showStrip(m, run.kind === 'reimagine' ? this.strip.at : 0);
        break;
      case 'error':
        this.showError(m.kind, m.message);
        this.ui.bar.value = 0;
        if (m.kind === 'load') {
          this.loadError = m.message;
          this.setStatus(`the model did not load: ${m.message}`);
          this.rejectReady?.(new EgoPmError('load', m.message));
        } else if (run) this.setStatus(`stopped: ${m.kind} error`);
        break;
      case 'cancelled':
        this.setStatus('cancelled');
        break;
    }
    this.emit(m.type, m);
    if (run && 'id' in m && m.id === run.id) {
      if (m.type === 'prediction') this.finish(() => run.resolve(m));
      else if (m.type === 'error') {
        const e = Object.assign(new EgoPmError(m.kind, m.message), { reported: true });
        this.finish(() => run.reject(e));
      }
      else if (m.type === 'cancelled') this.finish(() => run.reject(new EgoPmError('cancelled', 'cancelled')));
    } else if (run && m.type === 'error' && (m.kind === 'load' || m.id === null || m.id === undefined)) {
      // a prediction waiting for a model that will not come, or a message the worker could not read (no id):
      // the oldest pending run is the one it answers
      const e = Object.assign(new EgoPmError(m.kind, m.message), { reported: true });
      this.finish(() => run.reject(e));
    }
  }

  /** @param {() => void} settle */
  finish(settle) {
    this.running = null;
    this.setBusy(false);
    settle();
  }

  /** @param {boolean} busy */
  setBusy(busy) {
    const el = this.ui.form.elements;
    /** @type {HTMLButtonElement} */ (el.namedItem('run')).disabled = busy;
    /** @type {HTMLButtonElement} */ (el.namedItem('cancel')).disabled = !busy;
    /** @type {HTMLButtonElement} */ (el.namedItem('again')).disabled = busy || !this.lastRequest;
    /** @type {HTMLButtonElement} */ (el.namedItem('futures')).disabled = busy || !this.lastRequest || !this.loaded?.stage2;
  }

  /**
   * Predicts t = 2 and t = 3. Resolves with the `prediction` message; rejects
   * with an EgoPmError (kind input, busy, load, model or cancelled).
   * @param {{frames: [FrameSource, FrameSource], prompt: string, boxes?: number[][][] | null, steps?: number, seed?: number,
   *          guidance?: [number, number] | null, states?: number | null, actions?: (number[][] | null)[] | null}} input
   */
  async predict(input) {
    try {
      if (this.running) throw new EgoPmError('busy', 'a prediction is running; cancel it or wait for it');
      if (this.workerDead) this.startWorker();
      if (this.loadError) throw new EgoPmError('load', `the model did not load: ${this.loadError} (reload() tries again)`);
      checkOptions(input?.steps ?? this.steps, input?.seed ?? this.seed, input?.boxes, input?.guidance);
      checkStates(input?.states, input?.actions);
      if (!input || !Array.isArray(input.frames) || input.frames.length !== 2 || !input.frames[0] || !input.frames[1]) {
        throw new EgoPmError('input', 'give two frames (the previous and the last)');
      }
      if (typeof input.prompt !== 'string' || !input.prompt.trim()) {
        throw new EgoPmError('input', 'the prompt is empty; say what the hand should do');
      }
      const id = this.nextId++;
      const p = new Promise((resolve, reject) => { this.running = { id, resolve, reject, request: null, kind: 'predict', gen: 0, posted: false, cancel: false }; });
      this.setBusy(true);
      this.showError('', '');
      try {
        const frames = /** @type {[FrameInput, FrameInput]} */ (await Promise.all([
          frameInput(input.frames[0], 'previous frame'), frameInput(input.frames[1], 'last frame'),
        ]));
        await this.ready;
        const run = this.running;
        if (run?.id !== id) return await p; // settled meanwhile (the widget removed, the model reloaded)
        if (run.cancel) {
          // cancelled while its frames were read: nothing was sent to the worker, so the widget answers it
          const m = { type: 'cancelled', id };
          this.setStatus('cancelled');
          this.emit('cancelled', m);
          this.finish(() => run.reject(new EgoPmError('cancelled', 'cancelled')));
          return await p;
        }
        const request = {
          type: 'predict', id, frames, prompt: input.prompt, boxes: input.boxes ?? null,
          steps: input.steps ?? this.steps, seed: (input.seed ?? this.seed) >>> 0, guidance: input.guidance ?? null,
          states: input.states ?? null, actions: input.actions ?? null,
        };
        this.play(false);
        this.ui.strip.hidden = true;
        // the boxes copied: a caller (the demo page) may edit its arrays in place after the call
        this.lastRequest = { ...input, boxes: input.boxes ? input.boxes.map((/** @type {number[][]} */ f) => f.map((b) => b.slice())) : input.boxes };
        if (this.running?.id === id) this.running.request = this.lastRequest;
        this.viewer.start(frames[1], input.boxes ?? null);
        this.ui.narration.textContent = '';
        this.ui.timings.textContent = '';
        this.setStatus('predicting…');
        run.posted = true;
        this.worker?.postMessage(request, [...frames.map((f) => (f.kind === 'encoded' ? f.bytes.buffer : f.data.buffer))]);
      } catch (err) {
        const e = err instanceof EgoPmError ? err : new EgoPmError('input', String(/** @type {any} */ (err)?.message ?? err));
        this.running?.reject(e);
        this.running = null;
        this.setBusy(false);
      }
      return await p;
    } catch (err) {
      const e = /** @type {EgoPmError} */ (err);
      if (e.kind !== 'cancelled') {
        this.showError(e.kind ?? 'input', e.message);
        if (e.kind !== 'busy') {
          // nothing of an earlier prediction stays on screen as if it answered this one
          this.ui.narration.textContent = '';
          this.ui.timings.textContent = '';
          this.ui.bar.value = 0;
          if (!this.loadError) this.setStatus(`stopped: ${e.kind ?? 'input'} error`);
        }
        if (!(err && /** @type {any} */ (err).reported)) this.emit('error', { type: 'error', id: null, kind: e.kind ?? 'input', message: e.message });
      }
      throw err;
    }
  }

  /** Stops the running prediction between two steps (or before it starts, while its frames are read). */
  cancel() {
    const run = this.running;
    if (!run) return;
    if (run.kind === 'predict' && !run.posted) run.cancel = true;
    else this.worker?.postMessage({ type: 'cancel', id: run.id });
  }

  /** Starts the model worker afresh and loads the model again (after a failed load). */
  reload() {
    this.worker?.terminate();
    if (this.running) this.running.reject(new EgoPmError('cancelled', 'the model is being reloaded'));
    this.running = null;
    this.setBusy(false);
    this.startWorker();
  }

  /** Runs the last input again with the next seed. */
  tryAgain() {
    if (!this.lastRequest || this.running) return;
    this.seed = (Number.isInteger(this.seed) ? this.seed : 0) + 1;
    this.predict({ ...this.lastRequest, seed: undefined }).catch(() => {});
  }

  /**
   * Draws `k` futures of the last input (or `input`) with the seeds from
   * the widget's on, one after the other, and shows their t = 2 frames side
   * by side with a spread map: per pixel, the RMS deviation of the k frames
   * from their mean (black: they agree; yellow: ≥ 64 of 255 apart, where
   * the model is unsure). Resolves with {seeds, frames, spread, size}
   * (frames: each seed's [t2, t3] RGBA; spread: RGBA) and emits `futures`.
   * @param {number} [k]
   * @param {any} [input]
   */
  async futures(k = 4, input = undefined) {
    const base = input ?? this.lastRequest;
    if (!base) throw new EgoPmError('input', 'predict once first: the futures redraw the last input');
    if (!Number.isInteger(k) || k < 2 || k > 16) throw new EgoPmError('input', `futures: k must be an integer from 2 to 16, got ${k}`);
    const s0 = base.seed ?? this.seed;
    if (!Number.isInteger(s0)) throw new EgoPmError('input', `seed must be a whole number, not ${s0}`);
    const seeds = Array.from({ length: k }, (_, i) => (s0 + i) >>> 0);
    /** @type {[Uint8Array, Uint8Array][]} */
    const frames = [];
    let size = 0;
    for (const seed of seeds) {
      const m = await this.predict({ ...base, seed });
      if (!m.frames) throw new EgoPmError('model', 'this model draws no frames (no Stage II shipped)');
      frames.push(m.frames);
      size = m.size;
    }
    const spread = spreadMap(frames.map((f) => f[0]), size);
    this.showFutures(seeds, frames.map((f) => f[0]), spread, size);
    const detail = { seeds, frames, spread, size };
    this.emit('futures', detail);
    return detail;
  }

  /** @param {number[]} seeds @param {Uint8Array[]} t2 @param {Uint8Array} spread @param {number} size */
  showFutures(seeds, t2, spread, size) {
    const box = this.ui.futures;
    box.replaceChildren();
    /** @param {Uint8Array} rgba @param {string} label */
    const panel = (rgba, label) => {
      const fig = document.createElement('figure');
      const c = document.createElement('canvas');
      c.width = size; c.height = size;
      /** @type {CanvasRenderingContext2D} */ (c.getContext('2d')).putImageData(new ImageData(new Uint8ClampedArray(rgba), size, size), 0, 0);
      const cap = document.createElement('figcaption');
      cap.textContent = label;
      fig.append(c, cap);
      box.append(fig);
    };
    t2.forEach((f, i) => panel(f, `t=2, seed ${seeds[i]}`));
    panel(spread, 'spread (where they differ)');
    box.hidden = false;
  }

  /** Shows a prediction (the model's own or re-imagined) in the viewer and the narration. @param {any} m */
  show(m) {
    this.shown = m;
    const o = m.ood;
    this.ui.ood.hidden = !o?.flagged;
    this.ui.ood.textContent = o?.flagged
      ? `These frames do not look like the scenes the model was trained on (${o.nearest} is the nearest, and it is far: ` +
        `${o.score.toFixed(1)} against ${o.threshold.toFixed(1)} at most for its own val frames); the prediction is likely meaningless.`
      : '';
    this.viewer.prediction(m);
    this.ui.narration.textContent = m.states.slice(0, 2).map((/** @type {any} */ s, /** @type {number} */ i) => `t=${i + 2}: ${s.narration}`).join('   ');
  }

  /**
   * Draws the last prediction again with `actions` (per predicted state, boxes
   * [[x0, y0, x1, y1], …] in place of the model's, or null for its own): the
   * input it encoded is reused, only what depends on the action is computed.
   * Resolves with the `prediction` message.
   * @param {(number[][] | null)[]} actions
   */
  async reimagine(actions) {
    if (!this.base) throw new EgoPmError('input', 'predict once first: re-imagining redraws the last prediction');
    if (this.running) throw new EgoPmError('busy', 'a prediction is running; cancel it or wait for it');
    checkStates(this.base.states.length, actions);
    const id = this.nextId++;
    const gen = this.editGen;
    const p = new Promise((resolve, reject) => { this.running = { id, resolve, reject, request: null, kind: 'reimagine', gen }; });
    this.setBusy(true);
    this.worker?.postMessage({ type: 'reimagine', id, of: this.base.id, actions });
    return p;
  }

  /** Re-imagines `this.edits`, coalescing: while one runs, only the latest edit waits. */
  async queueReimagine() {
    this.wantActions = this.edits.slice();
    if (this.reimagining) return;
    this.reimagining = true;
    try {
      while (this.wantActions) {
        const a = this.wantActions;
        this.wantActions = null;
        await this.reimagine(a).catch(() => {});
      }
    } finally {
      this.reimagining = false;
    }
  }

  /** Back to the model's own prediction (the frames it drew, exactly); edits are dropped. */
  reset() {
    if (!this.base) return;
    this.edits = [];
    this.wantActions = null;
    this.editGen++;
    if (this.running?.kind === 'reimagine') this.worker?.postMessage({ type: 'cancel', id: this.running.id });
    this.show(this.base);
    this.editControl('reset').disabled = true;
    this.setStatus("the model's own prediction");
    this.emit('reset', this.base);
  }

  /**
   * A motion drawn on the input frame as the hand's boxes, one set a
   * predicted state: the hand moves as the pointer did, from where it was at
   * t = 1 (the centre of the last input frame's first box; without input
   * boxes, the model's own t = 2 box). State k of K is the model's own box
   * of that state (its size kept, on the frame) centred at that start plus
   * the path's displacement (k + 1)/K of the way along it. Other boxes stay
   * the model's.
   * @param {number[][]} points normalized [x, y], at least one
   * @returns {(number[][] | null)[]}
   */
  pathActions(points) {
    /** @type {number[]} */
    const along = [0];
    for (let i = 1; i < points.length; i++) along.push(along[i - 1] + Math.hypot(points[i][0] - points[i - 1][0], points[i][1] - points[i - 1][1]));
    const length = along[along.length - 1];
    /** @param {number} f */
    const at = (f) => {
      const want = f * length;
      let i = 1;
      while (i < points.length - 1 && along[i] < want) i++;
      if (points.length === 1 || length === 0) return points[points.length - 1];
      const seg = along[i] - along[i - 1] || 1;
      const u = Math.min(1, Math.max(0, (want - along[i - 1]) / seg));
      return [points[i - 1][0] + u * (points[i][0] - points[i - 1][0]), points[i - 1][1] + u * (points[i][1] - points[i - 1][1])];
    };
    const states = this.base.states;
    // where the hand was: the shown prediction's input box at t = 1, else its own t = 2 box, else (no box at
    // all) where the stroke began
    const from = this.baseRequest?.boxes?.[1]?.[0] ?? states[0].boxes[0];
    const [ox, oy] = from ? [(from[0] + from[2]) / 2 - points[0][0], (from[1] + from[3]) / 2 - points[0][1]] : [0, 0];
    return states.map((/** @type {any} */ st, /** @type {number} */ k) => {
      if (!st.boxes.length) return null; // no hand predicted in this state: the model's own (none)
      const [px, py] = at((k + 1) / states.length);
      const [cx, cy] = [px + ox, py + oy];
      return st.boxes.map((/** @type {number[]} */ b, /** @type {number} */ j) => {
        if (j > 0) return b.slice();
        const [w, h] = [b[2] - b[0], b[3] - b[1]];
        const x0 = Math.min(Math.max(cx - w / 2, 0), 1 - w), y0 = Math.min(Math.max(cy - h / 2, 0), 1 - h);
        return [x0, y0, x0 + w, y0 + h];
      });
    });
  }

  /**
   * Drags a predicted box (pointer down on it, move, release: the edit
   * stays), or, from anywhere else on the input frame, draws the hand's
   * motion (every predicted state's box follows it: `pathActions`).
   * @param {PointerEvent} e
   */
  pointer(e) {
    if (e.type === 'pointerdown') {
      if (!this.base?.frames || (this.running && this.running.kind !== 'reimagine')) return;
      const p = this.viewer.pick(e.clientX, e.clientY);
      if (p && p.panel === 0 && (p.state === null || p.state === undefined)) {
        this.path = { id: e.pointerId, x: e.clientX, y: e.clientY, start: [p.x, p.y], points: [[p.x, p.y]] };
        /** @type {Element} */ (e.target).setPointerCapture?.(e.pointerId);
        e.preventDefault();
        return;
      }
      if (!p || p.state === null || p.state === undefined || p.state >= this.shown.states.length) return;
      const boxes = (this.edits[p.state] ?? this.shown.states[p.state].boxes).map((/** @type {number[]} */ b) => b.slice());
      this.drag = { state: p.state, index: p.index, x: e.clientX, y: e.clientY, boxes };
      /** @type {Element} */ (e.target).setPointerCapture?.(e.pointerId);
      e.preventDefault();
      return;
    }
    if (this.path) {
      if (e.pointerId !== this.path.id) return; // another finger
      if (e.type !== 'pointermove') {
        this.path = null; // the edits stay; Reset drops them
        return;
      }
      const { points, start } = this.path;
      const [dx, dy] = this.viewer.delta(e.clientX - this.path.x, e.clientY - this.path.y);
      const q = [Math.min(Math.max(start[0] + dx, 0), 1), Math.min(Math.max(start[1] + dy, 0), 1)];
      const last = points[points.length - 1];
      if (Math.hypot(q[0] - last[0], q[1] - last[1]) < 0.005) return;
      points.push(q);
      this.edits = this.pathActions(points);
      if (!this.reimagining) this.edits.slice(0, 2).forEach((b, k) => b && this.viewer.action(k, b));
      this.editControl('reset').disabled = false;
      this.queueReimagine();
      return;
    }
    const d = this.drag;
    if (!d) return;
    if (e.type === 'pointermove') {
      const [dx, dy] = this.viewer.delta(e.clientX - d.x, e.clientY - d.y);
      const b = d.boxes[d.index];
      // the box keeps its size and stays on the frame
      const mx = Math.min(Math.max(dx, -b[0]), 1 - b[2]), my = Math.min(Math.max(dy, -b[1]), 1 - b[3]);
      const moved = d.boxes.map((/** @type {number[]} */ c, /** @type {number} */ k) => (k === d.index ? [c[0] + mx, c[1] + my, c[2] + mx, c[3] + my] : c));
      while (this.edits.length < d.state) this.edits.push(null);
      this.edits[d.state] = moved;
      // while a re-imagined prediction is on its way the box is drawn with it, box and frame together: a draw a
      // pointer move as well costs a CPU-rendered canvas a third of the re-render rate (docs/RESULTS.md)
      if (!this.reimagining) this.viewer.action(d.state, moved);
      this.editControl('reset').disabled = false;
      this.queueReimagine();
    } else {
      this.drag = null; // the edit stays; Reset drops it
    }
  }

  /**
   * Dreams on: the last input rolled out `k` states (t = 2 … t = k + 1), each
   * past t = 3 from the two before it, with the current edits; shown as a
   * filmstrip with play/pause and a scrubber. Resolves with the prediction.
   * @param {number} [k]
   */
  async dream(k = 12) {
    if (!this.lastRequest) throw new EgoPmError('input', 'predict once first: dreaming on rolls out the last input');
    const edits = this.edits.slice(0, k);
    return this.predict({ ...this.lastRequest, states: k, actions: edits.some((x) => x) ? edits : null });
  }

  /** The filmstrip of a rollout, showing state `at`. @param {any} m @param {number} [at] */
  showStrip(m, at = 0) {
    const size = m.size;
    const box = /** @type {HTMLElement} */ (this.ui.strip.querySelector('.frames'));
    box.replaceChildren();
    this.strip.frames = [];
    (m.frames ?? []).forEach((/** @type {Uint8Array} */ f, /** @type {number} */ i) => {
      const fig = document.createElement('figure');
      const c = stateCanvas(f, size, m.states[i].boxes);
      c.addEventListener('click', () => { this.play(false); this.showState(i); });
      const cap = document.createElement('figcaption');
      cap.textContent = `t=${i + 2}: ${m.states[i].narration}`;
      fig.append(c, cap);
      box.append(fig);
      this.strip.frames.push(c);
    });
    const scrub = this.stripControl('scrub');
    scrub.max = String(Math.max(0, this.strip.frames.length - 1));
    this.ui.strip.hidden = !this.strip.frames.length;
    this.showState(at);
  }

  /** The filmstrip's state `i` in the player. @param {number} i */
  showState(i) {
    const fr = this.strip.frames;
    if (!fr.length) return;
    this.strip.at = ((i % fr.length) + fr.length) % fr.length;
    const big = /** @type {HTMLCanvasElement} */ (this.ui.strip.querySelector('.big'));
    const src = fr[this.strip.at];
    big.width = src.width; big.height = src.height;
    /** @type {CanvasRenderingContext2D} */ (big.getContext('2d')).drawImage(src, 0, 0);
    fr.forEach((c, k) => c.classList.toggle('current', k === this.strip.at));
    this.stripControl('scrub').value = String(this.strip.at);
    const at = /** @type {HTMLElement} */ (this.ui.strip.querySelector('.at'));
    at.textContent = `t=${this.strip.at + 2} of t=2…t=${fr.length + 1}`;
  }

  /** Plays (true) or pauses (false) the filmstrip, two states a second. @param {boolean} on */
  play(on) {
    clearInterval(this.strip.timer);
    this.strip.timer = on ? setInterval(() => this.showState(this.strip.at + 1), 500) : null;
    this.stripControl('play').textContent = on ? 'Pause' : 'Play';
  }

  /**
   * The shown prediction's files: {gif, png, json} (an animated GIF of t = 1
   * and every predicted state, the same pictures as a PNG strip, the states
   * as JSON), the GIF and the strip made by the model's module as
   * `egopm predict --rollout` makes them.
   */
  async exportFiles() {
    const m = this.shown;
    if (!m?.frames) throw new EgoPmError('input', 'predict first: there are no drawn frames to export');
    const id = this.nextId++;
    const files = await new Promise((resolve, reject) => {
      this.exports.set(id, { resolve, reject });
      this.worker?.postMessage({ type: 'export', id, of: m.id });
    });
    const req = this.lastRequest ?? {};
    const json = {
      hands: m.states.map((/** @type {any} */ s) => s.boxes), narration: m.states.map((/** @type {any} */ s) => s.narration),
      robot_state: m.states.map((/** @type {any} */ s) => s.robot_state), states: m.states.length, seed: m.seed,
      prompt: req.prompt ?? null, action_boxes: this.edits.some((x) => x) ? this.edits : null, resolution: m.size, steps: m.steps,
    };
    return { gif: files.gif, png: files.strip_png, json: JSON.stringify(json, null, 1) + '\n' };
  }

  /** Downloads one of the shown prediction's files. @param {'gif' | 'png' | 'json'} kind */
  async download(kind) {
    try {
      const f = await this.exportFiles();
      const type = { gif: 'image/gif', png: 'image/png', json: 'application/json' }[kind];
      const a = document.createElement('a');
      a.href = URL.createObjectURL(new Blob([f[kind]], { type }));
      a.download = `egopm-rollout.${kind}`;
      a.click();
      setTimeout(() => URL.revokeObjectURL(a.href), 10_000);
    } catch (err) {
      this.showError(/** @type {any} */ (err).kind ?? 'model', /** @type {Error} */ (err).message);
      throw err;
    }
  }

  runFromControls() {
    const el = this.ui.form.elements;
    const file = (/** @type {string} */ n) => /** @type {HTMLInputElement} */ (el.namedItem(n)).files?.[0];
    const prev = file('prev'), last = file('last');
    const prompt = /** @type {HTMLInputElement} */ (el.namedItem('prompt')).value;
    if (!prev || !last) {
      this.showError('input', 'choose two frames: the previous and the last');
      this.emit('error', { type: 'error', id: null, kind: 'input', message: 'choose two frames: the previous and the last' });
      return;
    }
    this.predict({ frames: [prev, last], prompt }).catch(() => {});
  }
}

/**
 * Checks a prediction's options before anything is posted (the worker would
 * refuse them too, but an error here names the option).
 * @param {any} steps @param {any} seed @param {any} boxes @param {any} guidance
 */
function checkOptions(steps, seed, boxes, guidance) {
  const show = (/** @type {any} */ v) => (typeof v === 'number' ? String(v) : JSON.stringify(v));
  if (steps !== null && steps !== undefined && !(Number.isInteger(steps) && steps >= 1 && steps <= 1000)) {
    throw new EgoPmError('input', `steps must be a whole number from 1 to 1000, not ${show(steps)}`);
  }
  if (!(Number.isInteger(seed) && seed >= 0 && seed <= 0xffffffff)) {
    throw new EgoPmError('input', `seed must be a whole number from 0 to 4294967295, not ${show(seed)}`);
  }
  if (boxes !== null && boxes !== undefined) {
    const box = (/** @type {any} */ b) => Array.isArray(b) && b.length === 4 && b.every((v) => typeof v === 'number' && v >= 0 && v <= 1);
    if (!Array.isArray(boxes) || boxes.length !== 2 || !boxes.every((f) => Array.isArray(f) && f.length <= 2 && f.every(box))) {
      throw new EgoPmError('input', 'boxes: give two frames\' boxes, [[x0, y0, x1, y1], …] each (up to two, normalized to [0, 1]), or none');
    }
  }
  if (guidance !== null && guidance !== undefined &&
      !(Array.isArray(guidance) && guidance.length === 2 && guidance.every((g) => typeof g === 'number' && g >= 0 && g <= 20))) {
    throw new EgoPmError('input', 'guidance: give [action, text] scales between 0 and 20');
  }
}

/**
 * A rollout's states and their action overrides, checked before anything is posted.
 * @param {any} states @param {any} actions
 */
function checkStates(states, actions) {
  if (states !== null && states !== undefined && !(Number.isInteger(states) && states >= 2 && states <= 16)) {
    throw new EgoPmError('input', `states must be a whole number from 2 to 16, not ${JSON.stringify(states)}`);
  }
  if (actions === null || actions === undefined) return;
  const box = (/** @type {any} */ b) => Array.isArray(b) && b.length === 4 && b.every((v) => typeof v === 'number' && v >= 0 && v <= 1) &&
    b[0] < b[2] && b[1] < b[3];
  if (!Array.isArray(actions) || actions.length > (states ?? 2) ||
      !actions.every((a) => a === null || (Array.isArray(a) && a.length >= 1 && a.length <= 2 && a.every(box)))) {
    throw new EgoPmError('input', `actions: give, per predicted state (up to ${states ?? 2}), null or its boxes [[x0, y0, x1, y1], …] (one or two, normalized, x0 < x1, y0 < y1)`);
  }
}

/** A state's frame with its predicted boxes (magenta), at twice its size. @param {Uint8Array} rgba @param {number} size @param {number[][]} boxes */
function stateCanvas(rgba, size, boxes) {
  const c = document.createElement('canvas');
  c.width = 2 * size; c.height = 2 * size;
  const g = /** @type {CanvasRenderingContext2D} */ (c.getContext('2d'));
  const img = document.createElement('canvas');
  img.width = size; img.height = size;
  /** @type {CanvasRenderingContext2D} */ (img.getContext('2d')).putImageData(new ImageData(new Uint8ClampedArray(rgba), size, size), 0, 0);
  g.imageSmoothingEnabled = false;
  g.drawImage(img, 0, 0, 2 * size, 2 * size);
  g.strokeStyle = 'rgb(255, 60, 200)';
  g.lineWidth = 2;
  for (const b of boxes) g.strokeRect(b[0] * 2 * size, b[1] * 2 * size, (b[2] - b[0]) * 2 * size, (b[3] - b[1]) * 2 * size);
  return c;
}

/**
 * Per-pixel spread of k RGBA frames: the RMS over channels and frames of
 * each frame's deviation from their mean, drawn black (0) through red to
 * yellow (≥ 64 of 255), opaque.
 * @param {Uint8Array[]} frames @param {number} size @returns {Uint8Array}
 */
export function spreadMap(frames, size) {
  const n = size * size, k = frames.length;
  const out = new Uint8Array(4 * n);
  for (let p = 0; p < n; p++) {
    let se = 0;
    for (let c = 0; c < 3; c++) {
      let mean = 0;
      for (const f of frames) mean += f[4 * p + c];
      mean /= k;
      for (const f of frames) se += (f[4 * p + c] - mean) ** 2;
    }
    const v = Math.min(1, Math.sqrt(se / (3 * k)) / 64);
    out[4 * p] = Math.round(255 * Math.min(1, 2 * v));
    out[4 * p + 1] = Math.round(255 * Math.max(0, 2 * v - 1));
    out[4 * p + 2] = 0;
    out[4 * p + 3] = 255;
  }
  return out;
}

/** @param {import('./protocol.js').Timings} t */
export function timingText(t) {
  const f = (/** @type {number} */ x) => `${x.toFixed(0)} ms`;
  return `input ${f(t.input)} · Stage I ${f(t.stage1)} · denoising ${f(t.denoise)} · decoding ${f(t.decode)} · total ${f(t.total)}`;
}

if (!customElements.get('ego-pm')) customElements.define('ego-pm', EgoPm);
