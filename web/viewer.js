// @ts-check
// The widget's viewer on a 2D canvas: the last input frame with the past
// boxes (cyan), the predicted boxes of t = 2 (yellow) and t = 3 (magenta) and
// the trajectory through their centres; then t = 2 and t = 3 as they form,
// one preview per denoising step. Colours and layout follow the native
// CLI's overlay (crate/src/draw.rs).

const PANEL = 256;
const GAP = 8;
const LABEL = 18;
const COLORS = { past: '#00e5ff', t2: '#ffd400', t3: '#ff3df2' };

/** @typedef {[number, number, number, number]} Box */

export class Viewer {
  /** @param {HTMLElement} host */
  constructor(host) {
    this.canvas = document.createElement('canvas');
    this.canvas.width = 3 * PANEL + 2 * GAP;
    this.canvas.height = PANEL + LABEL;
    this.canvas.setAttribute('role', 'img');
    this.canvas.setAttribute('aria-label', 'the last input frame with the predicted hand boxes, and the predicted frames');
    host.append(this.canvas);
    this.g = /** @type {CanvasRenderingContext2D} */ (this.canvas.getContext('2d'));
    this.size = 64;
    this.hasFrames = true;
    this.reset();
    this.draw();
  }

  reset() {
    /** @type {CanvasImageSource | null} */
    this.input = null;
    /** @type {Box[] | null} */
    this.past = null;
    /** @type {Box[][]} */
    this.predicted = [[], []];
    /** @type {(HTMLCanvasElement | null)[]} */
    this.previews = [null, null];
    /** @type {string[]} */
    this.labels = ['t = 1 (input)', 't = 2', 't = 3'];
  }

  /** @param {number} size @param {boolean} hasFrames */
  setResolution(size, hasFrames) {
    this.size = size;
    this.hasFrames = hasFrames;
    this.draw();
  }

  /** @param {import('./protocol.js').FrameInput} frame @param {number[][][] | null} boxes */
  start(frame, boxes) {
    this.reset();
    this.past = boxes ? boxes.flat().map((b) => /** @type {Box} */ (b)) : null;
    this.pastCenters = boxes ? boxes.map((bs) => (bs[0] ? center(/** @type {Box} */ (bs[0])) : null)) : [];
    // copy now: the frame's bytes are transferred to the worker right after
    if (frame.kind === 'encoded') {
      createImageBitmap(new Blob([frame.bytes])).then((b) => { this.input = b; this.draw(); }, () => {});
    } else {
      const c = document.createElement('canvas');
      c.width = frame.width; c.height = frame.height;
      /** @type {CanvasRenderingContext2D} */ (c.getContext('2d')).putImageData(new ImageData(new Uint8ClampedArray(frame.data), frame.width, frame.height), 0, 0);
      this.input = c;
    }
    this.draw();
  }

  /** @param {number} frame @param {Box[]} boxes */
  action(frame, boxes) {
    this.predicted[frame] = boxes;
    this.draw();
  }

  /** @param {number} frame @param {number} index @param {number} total @param {number} size @param {Uint8Array} rgba */
  step(frame, index, total, size, rgba) {
    this.previews[frame] = toCanvas(rgba, size);
    this.labels[frame + 1] = `t = ${frame + 2}: step ${index + 1} of ${total}`;
    this.draw();
  }

  /** @param {import('./protocol.js').PredictionResponse} m */
  prediction(m) {
    this.predicted = m.states.map((s) => /** @type {Box[]} */ (s.boxes));
    if (m.frames) {
      this.previews = m.frames.map((f) => toCanvas(f, m.size));
      this.labels[1] = `t = 2 (predicted, ${m.steps} steps)`;
      this.labels[2] = `t = 3 (predicted, ${m.steps} steps)`;
    }
    this.draw();
  }

  draw() {
    const g = this.g;
    g.fillStyle = '#111';
    g.fillRect(0, 0, this.canvas.width, this.canvas.height);
    g.imageSmoothingEnabled = false;
    g.font = '12px system-ui, sans-serif';
    for (let p = 0; p < 3; p++) {
      const x = p * (PANEL + GAP);
      g.fillStyle = '#ddd';
      g.fillText(this.labels[p], x + 2, 13);
      g.fillStyle = '#222';
      g.fillRect(x, LABEL, PANEL, PANEL);
      const img = p === 0 ? this.input : this.previews[p - 1];
      if (img) g.drawImage(img, x, LABEL, PANEL, PANEL);
      else if (p > 0 && !this.hasFrames) {
        g.fillStyle = '#888';
        g.fillText('no frame model loaded', x + 60, LABEL + PANEL / 2);
      }
    }
    const box = (/** @type {number} */ p, /** @type {Box} */ b, /** @type {string} */ c, dashed = false) => {
      const x = p * (PANEL + GAP);
      g.strokeStyle = c;
      g.lineWidth = 2;
      g.setLineDash(dashed ? [5, 4] : []);
      g.strokeRect(x + b[0] * PANEL, LABEL + b[1] * PANEL, (b[2] - b[0]) * PANEL, (b[3] - b[1]) * PANEL);
      g.setLineDash([]);
    };
    for (const b of this.past ?? []) box(0, b, COLORS.past, true);
    const cols = [COLORS.t2, COLORS.t3];
    this.predicted.forEach((bs, f) => bs.forEach((b) => { box(0, b, cols[f]); box(f + 1, b, cols[f]); }));
    // trajectory: the past centres, then the predicted ones
    const pts = [...(this.pastCenters ?? []).filter((c) => c), ...this.predicted.filter((bs) => bs[0]).map((bs) => center(bs[0]))];
    if (pts.length > 1) {
      g.strokeStyle = '#fff';
      g.lineWidth = 1.5;
      g.beginPath();
      pts.forEach((c, i) => (i ? g.lineTo(c[0] * PANEL, LABEL + c[1] * PANEL) : g.moveTo(c[0] * PANEL, LABEL + c[1] * PANEL)));
      g.stroke();
      for (const c of pts) g.fillRect(c[0] * PANEL - 2, LABEL + c[1] * PANEL - 2, 4, 4);
    }
  }
}

/** @param {Box} b @returns {[number, number]} */
function center(b) {
  return [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2];
}

/** @param {Uint8Array} rgba @param {number} size */
function toCanvas(rgba, size) {
  const c = document.createElement('canvas');
  c.width = size; c.height = size;
  /** @type {CanvasRenderingContext2D} */ (c.getContext('2d')).putImageData(new ImageData(new Uint8ClampedArray(rgba), size, size), 0, 0);
  return c;
}
