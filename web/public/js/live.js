// A run's live stream: the WebSocket (reconnected when it drops) and the sample buffer the
// live charts draw from.

import {api, connectionFailed, liveProtocols, liveUrl, onConnection} from "./api.js";
import {lowerBound} from "./dom.js";
import {isFinal} from "./states.js";

const RECONNECT_S = [0.5, 1, 2, 3, 5];
const GAP_STEPS = 3; // a jump of more than this many sample periods is a gap

/**
 * The last samples of some channels in growable typed arrays: appending is amortised O(1),
 * a view of a time window is a set of subarrays (no copy), and samples at or before the last
 * time are ignored (so a reconnect's history does not duplicate what is already here).
 */
export class SampleBuffer {
  constructor(names, keepSeconds = 120, rate = 1000) {
    this.names = names;
    this.capacity = Math.ceil(keepSeconds * rate * 2);
    this.keep = Math.ceil(keepSeconds * rate);
    this.time = new Float64Array(this.capacity);
    this.columns = Object.fromEntries(names.map((n) => [n, new Float64Array(this.capacity)]));
    this.length = 0;
    this.total = 0; // samples appended over the buffer's life
  }

  get lastTime() {
    return this.length ? this.time[this.length - 1] : null;
  }

  /**
   * Append a frame: `time` array and {name: array}; returns the number of samples taken.
   * Samples missing before the frame (dropped live messages) leave a gap: a row of NaN between
   * the last sample and the frame's first, which the charts draw as a break in the lines.
   */
  append(time, channels) {
    let first = 0;
    const last = this.lastTime;
    if (last !== null) {
      while (first < time.length && time[first] <= last) first += 1;
    }
    const n = time.length - first;
    if (n <= 0) return 0;
    if (n > 1) this.step = (time[time.length - 1] - time[first]) / (n - 1);
    if (last !== null && this.step && time[first] - last > GAP_STEPS * this.step) {
      this.appendGap((last + time[first]) / 2);
    }
    if (this.length + n > this.capacity) this.compact(n);
    this.time.set(first ? time.slice(first) : time, this.length);
    for (const name of this.names) {
      const values = channels[name];
      const column = this.columns[name];
      for (let i = 0; i < n; i += 1) {
        const v = values ? values[first + i] : null;
        column[this.length + i] = v === null || v === undefined ? NaN : v;
      }
    }
    this.length += n;
    this.total += n;
    return n;
  }

  appendGap(at) {
    if (this.length + 1 > this.capacity) this.compact(1);
    this.time[this.length] = at;
    for (const name of this.names) this.columns[name][this.length] = NaN;
    this.length += 1;
  }

  compact(incoming) {
    const drop = Math.max(this.length - this.keep, this.length + incoming - this.capacity);
    this.time.copyWithin(0, drop, this.length);
    for (const column of Object.values(this.columns)) column.copyWithin(0, drop, this.length);
    this.length -= drop;
  }

  /**
   * uPlot data [time, ...names] of the samples from `start` (s) on. With more than
   * `maxPoints` samples, each bucket of k samples (k fixed by the window, buckets aligned to
   * the run's sample count so they do not shimmer as the window slides) gives its minimum
   * and maximum in time order: the chart draws the same envelope (peaks kept) from ~maxPoints
   * points instead of every sample.
   */
  view(names, start = -Infinity, maxPoints = Infinity) {
    const i0 = start > -Infinity ? lowerBound(this.time, start, this.length) : 0;
    const n = this.length - i0;
    if (n <= maxPoints) {
      return [this.time.subarray(i0, this.length),
              ...names.map((name) => this.columns[name].subarray(i0, this.length))];
    }
    return this.decimated(names, i0, Math.ceil(n / Math.max(1, Math.floor(maxPoints / 2))));
  }

  decimated(names, i0, k) {
    const dropped = this.total - this.length; // samples compacted away: keeps buckets aligned
    const first = Math.floor((i0 + dropped) / k) * k - dropped;
    const buckets = Math.ceil((this.length - first) / k);
    const time = new Float64Array(2 * buckets);
    const out = names.map(() => new Float64Array(2 * buckets));
    for (let b = 0; b < buckets; b += 1) {
      const s = Math.max(first + b * k, i0);
      const e = Math.min(first + (b + 1) * k, this.length);
      time[2 * b] = this.time[s];
      time[2 * b + 1] = this.time[e - 1];
      for (let c = 0; c < names.length; c += 1) {
        const column = this.columns[names[c]];
        let lo = Infinity; let hi = -Infinity; let iLo = s; let iHi = s; let gap = false;
        for (let i = s; i < e; i += 1) {
          const v = column[i];
          if (v < lo) { lo = v; iLo = i; }
          if (v > hi) { hi = v; iHi = i; }
          if (v !== v) gap = true;
        }
        // only NaN in the bucket, or a gap inside it (its times would bridge the gap): a break
        if (lo === Infinity || gap) { lo = NaN; hi = NaN; }
        out[c][2 * b] = iLo <= iHi ? lo : hi;
        out[c][2 * b + 1] = iLo <= iHi ? hi : lo;
      }
    }
    return [time, ...out];
  }

  /** Largest |value| of `name` over the samples from `start` on (NaN-free), or null. */
  maxAbs(name, start = -Infinity) {
    const i0 = start > -Infinity ? lowerBound(this.time, start, this.length) : 0;
    const column = this.columns[name];
    let best = null;
    for (let i = i0; i < this.length; i += 1) {
      const v = Math.abs(column[i]);
      if (v === v && (best === null || v > best)) best = v;
    }
    return best;
  }

  /** The number of samples from `start` (s) on. */
  countSince(start) {
    return this.length - lowerBound(this.time, start, this.length);
  }

  last(name) {
    return this.length ? this.columns[name][this.length - 1] : null;
  }
}

/**
 * Follow one run: `onMessage(message)` gets every message (hello, frame, event, state,
 * dropped, end); `onStatus({connected, state, attempt, ended})` every change of the link.
 * A socket that closes before the run's `end` is reopened with backoff; the server then sends
 * the recent history again (the buffer drops what it already has).
 */
export class LiveStream {
  constructor(runId, {channels, rate, onMessage, onStatus}) {
    this.runId = runId;
    this.params = {channels: channels ? channels.join(",") : null, rate: rate ?? null};
    this.onMessage = onMessage;
    this.onStatus = onStatus || (() => {});
    this.attempt = 0;
    this.ended = false;
    this.closed = false;
    this.socket = null;
    this.timer = null;
    this.unsubscribe = onConnection((online) => {
      if (online && !this.socket && !this.ended && !this.closed) this.open();
    });
    this.open();
  }

  open() {
    clearTimeout(this.timer);
    if (this.closed || this.ended) return;
    const socket = new WebSocket(liveUrl(this.runId, this.params), liveProtocols());
    this.socket = socket;
    socket.onopen = () => {
      this.attempt = 0;
      this.onStatus({connected: true, ended: false, attempt: 0});
    };
    socket.onmessage = (event) => {
      const message = JSON.parse(event.data);
      if (message.type === "end") this.ended = true;
      this.onMessage(message);
    };
    socket.onclose = () => {
      this.socket = null;
      if (this.closed) return;
      if (this.ended) {
        this.onStatus({connected: false, ended: true, attempt: 0});
        return;
      }
      this.lost();
    };
  }

  /** The socket dropped before the end: find out why, then retry. */
  async lost() {
    this.onStatus({connected: false, ended: false, attempt: this.attempt + 1});
    try {
      const run = await api("GET", `/runs/${this.runId}`); // 401 signs out; 404 stops here
      if (isFinal(run.state)) {
        this.ended = true;
        this.onMessage({type: "end", run_id: this.runId, state: run.state,
                        message: run.message, passed: run.passed, fromRest: true});
        this.onStatus({connected: false, ended: true, attempt: 0});
        return;
      }
    } catch (error) {
      if (error.status === 404) {
        this.closed = true;
        return;
      }
      connectionFailed();
    }
    const delay = RECONNECT_S[Math.min(this.attempt, RECONNECT_S.length - 1)];
    this.attempt += 1;
    this.timer = setTimeout(() => this.open(), delay * 1000);
  }

  close() {
    this.closed = true;
    clearTimeout(this.timer);
    this.unsubscribe();
    if (this.socket) this.socket.close();
  }
}
