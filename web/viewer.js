// @ts-check
// The widget's viewer: the last input frame with the input boxes (t = 0 gray,
// t = 1 white), the predicted boxes (t = 2 yellow, t = 3 magenta) and the
// trajectory through their centres (cyan; a second hand's orange); then t = 2
// and t = 3 as they form, one preview per denoising step.
//
// What is shown and where is Rust (egopm::scene::Overlay, the layout the
// CLI's overlay.png uses too); it is drawn with wgpu on WebGPU if the
// browser has it, else on WebGL2, else on a plain 2D canvas from the CPU
// raster of the same scene. The `renderer` option picks one ('webgpu',
// 'webgl2', '2d'; default 'auto' tries them in that order).
// the viewer's own small module (no model): the worker loads the model's, pkg/
import init, { GpuViewer, ViewerScene } from '../pkg-viewer/egopm.js';
import { initModule } from './cached.js';

/** @typedef {[number, number, number, number]} Box */
/** @typedef {'webgpu' | 'webgl2' | '2d'} Backend */

/** @type {Promise<unknown> | null} */
let wasm = null;

export class Viewer {
  /**
   * @param {HTMLElement} host
   * @param {() => string | null} [renderer] read once the wasm module is up (so an attribute set right after construction counts)
   */
  constructor(host, renderer = () => 'auto') {
    this.host = host;
    /** @type {HTMLCanvasElement} */
    this.canvas = this.newCanvas();
    /** @type {ViewerScene | null} */
    this.scene = null;
    /** @type {GpuViewer | null} */
    this.gpu = null;
    /** @type {CanvasRenderingContext2D | null} */
    this.g = null;
    /** @type {Backend | null} */
    this.backend = null;
    /** why the renderers before the one in use did not start @type {string[]} */
    this.failures = [];
    /** calls made before the renderer started @type {(() => void)[]} */
    this.pending = [];
    /** every change since the last reset, to rebuild the scene if a renderer dies mid-call @type {((s: ViewerScene) => void)[]} */
    this.log = [];
    this.generation = 0;
    this.drawQueued = false;
    /** resolves with the backend in use @type {Promise<Backend>} */
    this.size = 64;
    this.hasFrames = true;
    this.ready = this.boot(renderer);
  }

  newCanvas() {
    const c = document.createElement('canvas');
    c.setAttribute('role', 'img');
    c.setAttribute('aria-label', 'the last input frame with the predicted hand boxes, and the predicted frames');
    if (this.canvas) this.canvas.replaceWith(c);
    else this.host.append(c);
    this.canvas = c;
    return c;
  }

  /** @param {() => string | null} choose @returns {Promise<Backend>} */
  async boot(choose) {
    wasm ??= initModule(init, new URL('../pkg-viewer/egopm_bg.wasm', import.meta.url));
    await wasm;
    const renderer = choose() ?? 'auto';
    this.scene = new ViewerScene(this.size, this.hasFrames);
    this.fit();
    /** @type {Backend[]} */
    const order = renderer === 'webgpu' || renderer === 'webgl2' || renderer === '2d'
      ? [renderer] : ['webgpu', 'webgl2'];
    await this.startRenderer(order);
    return /** @type {Backend} */ (this.backend);
  }

  /**
   * Starts the first renderer of `order` that works on a fresh canvas (else
   * the 2D canvas), then runs the calls that waited and draws.
   * @param {Backend[]} order
   */
  async startRenderer(order) {
    for (const b of order) {
      if (b === '2d') break;
      try {
        this.gpu = await GpuViewer.create(this.canvas, b);
        this.backend = b;
        if (b === 'webgl2') {
          const c = this.canvas;
          c.addEventListener('webglcontextlost', (e) => {
            e.preventDefault();
            if (this.canvas === c) this.fallback('webgl2: the context was lost');
          }, { once: true });
        }
        break;
      } catch (e) {
        this.failures.push(`${b}: ${/** @type {Error} */ (e).message ?? e}`);
        this.newCanvas(); // a canvas keeps the context type it was first asked for
        this.fit();
      }
    }
    if (!this.gpu) this.use2d();
    this.canvas.dataset.renderer = /** @type {string} */ (this.backend);
    for (const f of this.pending.splice(0)) f();
    this.draw();
    // a WebGPU device is lost asynchronously and silently: look now and then (a draw looks too)
    this.watchdog ??= setInterval(() => { if (this.gpu?.lost()) this.draw(); }, 500);
  }

  /**
   * The renderer in use died (a lost WebGPU device, a lost WebGL context, a
   * failed draw): record why, rebuild the scene from the log and go on with
   * the next renderer (WebGPU -> WebGL2 -> 2D) on a fresh canvas.
   * @param {string} why
   */
  async fallback(why) {
    if (!this.backend || this.backend === '2d') return;
    this.failures.push(why);
    const from = this.backend;
    try { this.gpu?.free(); } catch { /* already unusable */ }
    this.gpu = null;
    this.backend = null; // calls wait in `pending` until the next renderer is up
    this.scene = new ViewerScene(this.size, this.hasFrames);
    for (const f of this.log) f(this.scene);
    this.newCanvas();
    this.fit();
    await this.startRenderer(from === 'webgpu' ? ['webgl2'] : []);
  }

  use2d() {
    try { this.gpu?.free(); } catch { /* already unusable */ }
    this.gpu = null;
    if (this.backend) this.newCanvas();
    this.fit();
    this.g = /** @type {CanvasRenderingContext2D} */ (this.canvas.getContext('2d'));
    this.backend = '2d';
    this.canvas.dataset.renderer = '2d';
  }

  fit() {
    if (!this.scene) return;
    const w = this.scene.width(), h = this.scene.height();
    if (this.canvas.width !== w) this.canvas.width = w;
    if (this.canvas.height !== h) this.canvas.height = h;
  }

  /**
   * Runs `f` on the scene now, or once the renderer has started; then redraws.
   * @param {(s: ViewerScene) => void} f @param {boolean} [reset] f starts the scene afresh
   */
  update(f, reset = false) {
    const run = () => {
      if (reset) this.log = [];
      this.log.push(f);
      f(/** @type {ViewerScene} */ (this.scene));
      this.drawSoon();
    };
    if (this.backend) run();
    else this.pending.push(run);
  }

  /** @param {number} size @param {boolean} hasFrames */
  setResolution(size, hasFrames) {
    this.size = size;
    this.hasFrames = hasFrames;
    this.update((s) => s.reset(size, hasFrames), true);
  }

  /** @param {import('./protocol.js').FrameInput} frame @param {number[][][] | null} boxes */
  start(frame, boxes) {
    // copy the frame now: its bytes are transferred to the worker right after
    const gen = ++this.generation;
    /** @type {Promise<CanvasImageSource>} */
    const src = frame.kind === 'encoded'
      ? createImageBitmap(new Blob([frame.bytes]))
      : Promise.resolve(rgbaCanvas(new Uint8ClampedArray(frame.data), frame.width, frame.height));
    const [size, hasFrames] = [this.size, this.hasFrames];
    this.update((s) => {
      s.reset(size, hasFrames);
      s.set_inputs(boxes?.[0] ?? null, boxes?.[1] ?? null);
    }, true);
    src.then((img) => this.update((s) => {
      if (gen !== this.generation) return;
      const side = s.panel();
      const c = document.createElement('canvas');
      c.width = side; c.height = side;
      const g = /** @type {CanvasRenderingContext2D} */ (c.getContext('2d'));
      g.imageSmoothingQuality = 'high';
      g.drawImage(img, 0, 0, side, side);
      s.set_input(side, side, new Uint8Array(g.getImageData(0, 0, side, side).data.buffer));
    }), () => {});
  }

  /** @param {number} frame @param {Box[]} boxes */
  action(frame, boxes) {
    this.update((s) => s.set_predicted(frame, boxes));
  }

  /** @param {number} frame @param {number} index @param {number} total @param {number} size @param {Uint8Array} rgba */
  step(frame, index, total, size, rgba) {
    this.update((s) => s.set_frame(frame, size, rgba, `t=${frame + 2}: step ${index + 1} of ${total}`));
  }

  /** t = 2 and t = 3 of a prediction (a rollout's later states are in the widget's filmstrip). @param {import('./protocol.js').PredictionResponse} m */
  prediction(m) {
    this.update((s) => {
      m.states.slice(0, 2).forEach((st, i) => s.set_predicted(i, st.boxes));
      (m.frames ?? []).slice(0, 2).forEach((f, i) => s.set_frame(i, m.size, f, `t=${i + 2} (${m.steps} step${m.steps === 1 ? '' : 's'})`));
    });
  }

  /** Canvas pixels per CSS pixel (the canvas may be shown scaled). */
  scale() {
    const r = this.canvas.getBoundingClientRect();
    return [this.canvas.width / (r.width || 1), this.canvas.height / (r.height || 1)];
  }

  /**
   * What lies under a pointer at (clientX, clientY): {panel, x, y, state,
   * index} (egopm's scene: the layout is Rust's), or null.
   * @param {number} clientX @param {number} clientY
   * @returns {{panel: number, x: number, y: number, state?: number | null, index?: number | null} | null}
   */
  pick(clientX, clientY) {
    if (!this.scene) return null;
    const r = this.canvas.getBoundingClientRect();
    const [sx, sy] = this.scale();
    return this.scene.pick((clientX - r.left) * sx, (clientY - r.top) * sy) ?? null;
  }

  /** A pointer's movement in CSS pixels as a normalized movement on a frame panel. @param {number} dx @param {number} dy */
  delta(dx, dy) {
    if (!this.scene) return [0, 0];
    const [sx, sy] = this.scale();
    const side = this.scene.panel();
    return [dx * sx / side, dy * sy / side];
  }

  /** The CPU raster of what is shown (what the 2D canvas draws; the GPU renderers draw the same pixels). */
  pixels() {
    const s = /** @type {ViewerScene} */ (this.scene);
    return { width: s.width(), height: s.height(), data: s.rasterize() };
  }

  /** What the GPU renderer draws, read back through it (null on a 2D canvas). @returns {Promise<{width: number, height: number, data: Uint8Array} | null>} */
  async gpuPixels() {
    if (!this.gpu || !this.scene) return null;
    const s = this.scene;
    return { width: s.width(), height: s.height(), data: await this.gpu.read_back(s) };
  }

  /**
   * Draws at the next animation frame, once however many changes came
   * before it (a drag's pointer moves and the re-imagined frames arrive
   * faster than a screen shows them); at once where the page has no
   * animation frames (a hidden page draws when it is shown again).
   */
  drawSoon() {
    if (this.drawQueued) return;
    if (typeof requestAnimationFrame !== 'function') return this.draw();
    this.drawQueued = true;
    requestAnimationFrame(() => {
      this.drawQueued = false;
      this.draw();
    });
  }

  draw() {
    if (!this.scene || !this.backend) return;
    this.fit();
    if (this.gpu) {
      const lost = this.gpu.lost();
      if (lost) {
        this.fallback(`${this.backend}: the device was lost (${lost})`);
        return;
      }
      try {
        this.gpu.render(this.scene);
        return;
      } catch (e) {
        // a renderer that failed mid-call may leave the scene object unusable: `fallback` rebuilds it from the log
        this.fallback(`${this.backend} while drawing: ${/** @type {Error} */ (e).message ?? e}`);
        return;
      }
    }
    const { width, height, data } = this.pixels();
    /** @type {CanvasRenderingContext2D} */ (this.g).putImageData(new ImageData(new Uint8ClampedArray(data.buffer, data.byteOffset, data.length), width, height), 0, 0);
  }
}

/** @param {Uint8ClampedArray} data @param {number} w @param {number} h */
function rgbaCanvas(data, w, h) {
  const c = document.createElement('canvas');
  c.width = w; c.height = h;
  /** @type {CanvasRenderingContext2D} */ (c.getContext('2d')).putImageData(new ImageData(data, w, h), 0, 0);
  return c;
}
