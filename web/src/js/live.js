// The live feed: the API's WebSocket, kept open.
//
// Reconnects with exponential backoff (with jitter) whenever the socket closes; pings
// every few seconds and treats a connection that has said nothing for a while as dead,
// so a silent network is noticed as surely as a closed one. Subscriptions are replayed
// on every new connection. A close with 4401 (credentials refused) is final.
const PING_MS = 5_000;
const SILENT_MS = 12_000;

// Show a socket's state on its indicator (`reconnecting`: the words while it waits to retry).
export function showLinkState(link, state, reconnecting) {
  const text = { live: "live", connecting: "connecting", reconnecting, refused: "refused" };
  link.dataset.state = state;
  link.textContent = text[state];
}

export class LiveSocket {
  constructor({ url, onFrame, onStatus = () => {}, minDelayMs = 500, maxDelayMs = 30_000 }) {
    this.url = url; // a function: the URL of each new connection
    this.onFrame = onFrame;
    this.onStatus = onStatus;
    this.minDelayMs = minDelayMs;
    this.maxDelayMs = maxDelayMs;
    this.topics = new Map();
    this.attempt = 0;
    this.ws = null;
    this.timer = null;
    this.stopped = false;
    this.lastFrameMs = 0; // when the server last said anything
    this.lastPingMs = 0;
    this.tick = setInterval(() => this.#check(), 1000);
    addEventListener("online", () => {
      if (!this.ws && !this.stopped && this.attempt > 0) this.#connect(); // no need to wait
    });
  }

  start() {
    this.stopped = false;
    this.#connect();
    return this;
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    clearInterval(this.tick);
    this.ws?.close(1000);
  }

  get live() {
    return this.ws?.readyState === WebSocket.OPEN && this.hello === true;
  }

  subscribe(topic, id) {
    const name = id === undefined ? topic : `${topic}:${id}`;
    if (this.topics.has(name)) return;
    this.topics.set(name, { topic, id });
    if (this.live) this.#send({ op: "subscribe", topic, id });
  }

  unsubscribe(topic, id) {
    const name = id === undefined ? topic : `${topic}:${id}`;
    if (!this.topics.delete(name)) return;
    if (this.live) this.#send({ op: "unsubscribe", topic, id });
  }

  #send(message) {
    try {
      this.ws.send(JSON.stringify(message));
    } catch {
      /* closing: the next connection subscribes again */
    }
  }

  #connect() {
    clearTimeout(this.timer);
    this.hello = false;
    this.onStatus({ state: "connecting", attempt: this.attempt });
    const ws = (this.ws = new WebSocket(this.url()));
    ws.onmessage = (event) => {
      if (ws !== this.ws) return;
      this.lastFrameMs = Date.now();
      let frame;
      try {
        frame = JSON.parse(event.data);
      } catch {
        return;
      }
      if (frame.type === "hello") {
        this.hello = true;
        this.attempt = 0;
        for (const { topic, id } of this.topics.values()) this.#send({ op: "subscribe", topic, id });
        this.onStatus({ state: "live", hello: frame.data });
      }
      this.onFrame(frame);
    };
    ws.onclose = (event) => {
      if (ws === this.ws) this.#lost(event.code);
    };
  }

  #lost(code) {
    this.ws = null;
    this.hello = false;
    if (this.stopped) return;
    if (code === 4401) {
      this.onStatus({ state: "refused" });
      return;
    }
    const base = Math.min(this.maxDelayMs, this.minDelayMs * 2 ** this.attempt);
    const delay = Math.round(base * (0.75 + 0.5 * Math.random()));
    this.attempt += 1;
    this.onStatus({ state: "reconnecting", delayMs: delay, attempt: this.attempt });
    this.timer = setTimeout(() => this.#connect(), delay);
  }

  #check() {
    if (!this.live) return;
    const now = Date.now();
    if (now - this.lastFrameMs > SILENT_MS) {
      const ws = this.ws; // a silent connection is as good as a dead one
      this.#lost(4000);
      ws.close(4000, "silent");
    } else if (now - this.lastFrameMs > PING_MS && now - this.lastPingMs > PING_MS) {
      this.lastPingMs = now;
      this.#send({ op: "ping" });
    }
  }
}
