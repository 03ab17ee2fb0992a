// Types of avalips-web (hand-written; the package is plain ES modules, no build step).

/** One animation frame: time `index / 25` s, weights in `shapes` order, each in [0, 1]. */
export interface Frame {
  index: number;
  time: number;
  weights: Float32Array;
}

/** A parsed model file (tools/export_web_model.py). */
export interface Model {
  header: Record<string, unknown>;
  tensors: Record<string, Float32Array>;
  name: string;
  classes: string[];
  config: {
    n_features: number;
    conv_layers: number;
    kernel_size: number;
    channels: number;
    lstm_hidden: number;
    n_classes: number;
    phoneme_head: boolean;
    delay_frames: number;
  };
  lookaheadMs: number;
  visemeSet: string;
  features: Record<string, unknown>;
}

/** A model: URL (fetched), the file's bytes, or a parsed Model. Default: the packaged one. */
export type ModelSource = string | URL | ArrayBuffer | ArrayBufferView | Model;

export interface LipSyncOptions {
  /** Must equal the model's viseme set (e.g. "oculus15") when given. */
  visemeSet?: string | null;
  /** Rate of the PCM pushed (Hz), when push() is called without one. Default 25000. */
  sampleRate?: number | null;
  /** Silence gate level in dBFS (default -40); null switches the gate off. */
  silenceGateDb?: number | null;
  /** One-pole smoothing time constant (ms); 0 (default) is off. */
  smoothingMs?: number;
  /** Per-viseme gains by shape or class name, e.g. {viseme_aa: 1.2}. */
  gains?: Record<string, number> | null;
  /** Keep viseme_sil (receiving the neutral weight) as the first shape. Default true. */
  silenceTarget?: boolean;
  /** Run the matrix products in WebAssembly SIMD where available. Default true. */
  wasm?: boolean;
  /** Another LipSync's handover(sampleRate).prepared (tables, filter, laid-out weights:
   * copied, not computed); `lazy: true` copies the weights in by load() calls. */
  prepared?: Prepared & { lazy?: boolean };
}

/** What building a stream computes (LipSync.handover): structured-cloneable. */
export interface Prepared {
  fx: object;
  fir: object | null;
  /** The WebAssembly network's memory image, or null for the plain-JS network. */
  net: Float32Array | null;
}

export class LipSync {
  constructor(model: Model, options?: LipSyncOptions);
  /** Morph-target names of every frame's weights, e.g. ["viseme_sil", "viseme_PP", ...]. */
  readonly shapes: string[];
  readonly classes: string[];
  readonly visemeSet: string;
  readonly lookaheadMs: number;
  readonly fps: number;
  readonly framesEmitted: number;
  /** "wasm-simd" or "js". */
  readonly backend: string;
  /** Add mono float32 PCM; returns the frames whose 130 ms of lookahead has now arrived. */
  push(pcm: Float32Array, sampleRate?: number): Frame[];
  /** End of the stream: the remaining frames (the audio continued by silence). */
  flush(): Frame[];
  /** Start a new stream at frame 0. */
  reset(): void;
  /** Build the resampler for input at `sampleRate` now instead of in the first push. */
  prepare(sampleRate: number): void;
  /** The stream for input at `sampleRate`, computed here, for another thread to build with
   * copies only: `new LipSync(model, {...options, prepared})`. */
  handover(sampleRate: number): { model: Model; prepared: Prepared };
  /** Copy up to `floats` more of lazily handed-over weights in; true once all are in. */
  load(floats?: number): boolean;
}

export function parseModel(buffer: ArrayBuffer | ArrayBufferView, where?: string): Model;
export function loadModelBytes(model?: string | URL | ArrayBuffer | ArrayBufferView): Promise<ArrayBuffer>;
export function loadModel(model?: ModelSource): Promise<Model>;
export const DEFAULT_MODEL_URL: string;

/** A lip-sync stream on the calling thread (main thread, worker, or offline). */
export function createLipSync(options?: LipSyncOptions & { model?: ModelSource }): Promise<LipSync>;

export interface LipSyncNode {
  /** Connect audio into this node; its output is silence. */
  readonly node: AudioWorkletNode;
  readonly shapes: string[];
  readonly classes: string[];
  readonly lookaheadMs: number;
  /** Called on the main thread with each frame the worklet finishes. */
  onframe: ((frame: Frame) => void) | null;
  /** End the stream; resolves once its last frames have been delivered to onframe. */
  flush(): Promise<unknown>;
  reset(): void;
  /** Render-quantum timing inside the worklet: {quanta, maxMs, totalMs, over}. */
  getStats(): Promise<{ stats: { quanta: number; maxMs: number; totalMs: number; over: number }; budgetMs: number }>;
  disconnect(): void;
}

/** The same stream in an AudioWorklet of `context` (real-time or offline). */
export function createLipSyncNode(
  context: BaseAudioContext,
  options?: LipSyncOptions & { model?: string | URL | ArrayBuffer | ArrayBufferView; onframe?: (frame: Frame) => void },
): Promise<LipSyncNode>;

/** Anything three.js-like with traverse() over meshes carrying morph targets. */
export interface MorphTargetRoot {
  traverse(fn: (o: { morphTargetDictionary?: Record<string, number>; morphTargetInfluences?: number[] }) => void): void;
}

export interface MorphTargetBinding {
  /** Shapes found on some mesh, and those on none. */
  bound: string[];
  missing: string[];
  /** Write weights (in the bound `shapes` order) into every mesh's morphTargetInfluences. */
  apply(weights: ArrayLike<number>): void;
  reset(): void;
}

/** Bind shape names to the morph targets of every mesh under `object` (case-insensitive fallback). */
export function bindMorphTargets(object: MorphTargetRoot, shapes: string[]): MorphTargetBinding;

export class StreamResampler {
  constructor(srIn: number, srOut?: number);
  readonly delayMs: number;
  push(x: Float32Array): Float32Array;
  /** push(), but the result may be a view that the next call overwrites (no allocation). */
  pushView(x: Float32Array): Float32Array;
  flush(): Float32Array;
  reset(): void;
}
