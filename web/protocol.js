// @ts-check
// The message protocol between the page (<ego-pm>) and the model worker.
// It mirrors `egopm::web::protocol` (crate/src/web/protocol.rs) variant for
// variant and field for field; crate/tests/session.rs checks that both name
// the same ones. Every message has a `type`; bytes travel as Uint8Arrays.

/**
 * Page -> worker.
 * @typedef {LoadRequest | PredictRequest | ReimagineRequest | ExportRequest | CancelRequest} Request
 *
 * @typedef {object} LoadRequest   Fetch, cache, check and load a model manifest's files.
 * @property {'load'} type
 * @property {string} manifest     absolute URL of the model manifest (assets/model.json)
 *
 * @typedef {object} PredictRequest
 * @property {'predict'} type
 * @property {number} id
 * @property {[FrameInput, FrameInput]} frames   the two past frames, oldest first
 * @property {string} prompt
 * @property {[Box[], Box[]] | null} [boxes]     the two frames' hand boxes, normalized xyxy, up to two each
 * @property {number | null} [steps]             denoising steps (the model's default when absent)
 * @property {number | null} [seed]              starting noise (u32)
 * @property {[number, number] | null} [guidance] classifier-free guidance scales [action, text] (the model's own when absent)
 * @property {number | null} [states]            states to predict, 2 (t = 2, t = 3) to 16: a rollout ("dream on")
 * @property {(Box[] | null)[] | null} [actions]  boxes to act with in place of Stage I's, per predicted state (null: its own)
 *
 * @typedef {object} ReimagineRequest  The last prediction drawn again under other actions; its encoded input reused.
 *   Answered like a prediction without `step` previews (the redraw is shown whole).
 * @property {'reimagine'} type
 * @property {number} id
 * @property {number} of                          the last prediction's id
 * @property {(Box[] | null)[]} actions           per predicted state (null: Stage I's own)
 *
 * @typedef {object} ExportRequest  The last finished prediction's files (what `egopm predict --rollout` writes).
 * @property {'export'} type
 * @property {number} id
 * @property {number} of
 *
 * @typedef {object} CancelRequest
 * @property {'cancel'} type
 * @property {number} id
 *
 * @typedef {EncodedFrame | RgbaFrame} FrameInput
 * @typedef {object} EncodedFrame  An image file's bytes (PNG or JPEG), checked and decoded by the model.
 * @property {'encoded'} kind
 * @property {string} name
 * @property {Uint8Array} bytes
 * @typedef {object} RgbaFrame     Raw pixels (a canvas's ImageData).
 * @property {'rgba'} kind
 * @property {string} name
 * @property {number} width
 * @property {number} height
 * @property {Uint8Array} data
 *
 * @typedef {[number, number, number, number]} Box  x0, y0, x1, y1 in [0, 1]
 */

/**
 * Worker -> page.
 * @typedef {ProgressResponse | LoadResponse | ActionResponse | StepResponse | PredictionResponse | ExportResponse | ErrorResponse | CancelledResponse} Response
 *
 * @typedef {object} ProgressResponse  Download bytes (per file) or denoising steps done (both frames).
 * @property {'progress'} type
 * @property {'download' | 'steps'} phase
 * @property {number} loaded
 * @property {number} total
 * @property {string | null} file
 *
 * @typedef {object} LoadResponse
 * @property {'load'} type
 * @property {ModelInfo} stage1
 * @property {ModelInfo | null} stage2   null: no Stage II model, boxes and narration only
 * @property {number} resolution
 * @property {number} default_steps
 * @property {number} ms
 *
 * @typedef {object} ActionResponse  Stage I's action and narration of one predicted frame.
 * @property {'action'} type
 * @property {number} id
 * @property {number} frame           0: t = 2, 1: t = 3
 * @property {Box[]} boxes
 * @property {string} narration
 * @property {number} ms
 *
 * @typedef {object} StepResponse    One denoising step and its decoded preview.
 * @property {'step'} type
 * @property {number} id
 * @property {number} frame
 * @property {number} index
 * @property {number} total
 * @property {number} timestep
 * @property {number} ms
 * @property {number} size
 * @property {Uint8Array} rgba        size x size RGBA
 *
 * @typedef {object} PredictionResponse
 * @property {'prediction'} type
 * @property {number} id
 * @property {StatePrediction[]} states          t = 2, t = 3 (and a rollout's later states)
 * @property {Uint8Array[] | null} frames         RGBA frames, one per state (null without Stage II)
 * @property {number} size
 * @property {number | null} steps
 * @property {number} seed
 * @property {boolean} prompt_truncated
 * @property {string[]} notes                      what was changed in the input (resizes, ...)
 * @property {Timings} timings_ms
 * @property {number | null} memory_bytes         the wasm module's linear memory after the prediction
 * @property {OodCheck | null} ood              how unlike the training domains the input frames look (null: no statistics)
 *
 * @typedef {object} ExportResponse  A finished prediction's files.
 * @property {'export'} type
 * @property {number} id
 * @property {number} of
 * @property {Uint8Array} gif                    every state animated (t = 1, the last input, then each predicted frame)
 * @property {Uint8Array} strip_png              the same pictures side by side
 *
 * @typedef {object} ErrorResponse
 * @property {'error'} type
 * @property {number | null} id
 * @property {'input' | 'load' | 'not_loaded' | 'busy' | 'protocol' | 'model'} kind
 * @property {string} message
 *
 * @typedef {object} CancelledResponse
 * @property {'cancelled'} type
 * @property {number} id
 *
 * @typedef {object} ModelInfo
 * @property {number} bytes
 * @property {string} sha256
 *
 * @typedef {object} StatePrediction
 * @property {Box[]} boxes
 * @property {number[]} box_presence
 * @property {number[]} robot_state
 * @property {string} narration
 *
 * @typedef {object} OodCheck  The out-of-domain check of a prediction's input frames.
 * @property {number} score        the highest input frame's distance to its nearest training domain (about 1: like it)
 * @property {number} threshold    chosen on the val split
 * @property {boolean} flagged     score > threshold: the frames look unlike every training domain
 * @property {string} nearest      that domain's name
 *
 * @typedef {object} Timings  milliseconds
 * @property {number} input
 * @property {number} stage1
 * @property {number} denoise
 * @property {number} decode
 * @property {number} total
 */

/** Images above this many pixels are refused (the model refuses them too). */
export const MAX_PIXELS = 20_000_000;
