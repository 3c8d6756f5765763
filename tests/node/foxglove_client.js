// Foxglove's own client library (@foxglove/ws-protocol FoxgloveClient, which offers only the spec's subprotocol
// foxglove.websocket.v1) against the live view: connect (retrying until the deadline), wait for serverInfo and the
// advertised channels, subscribe to TOPIC and count its messages. Prints one JSON line; exit 0 when WANT messages
// arrived, 1 otherwise. Usage: node foxglove_client.js URL TOPIC WANT DEADLINE_S   (NODE_PATH: the npm install dir)
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, topic, want, deadlineS] = [process.argv[2], process.argv[3], Number(process.argv[4]),
  Number(process.argv[5])];
const deadline = Date.now() + deadlineS * 1000;
const result = { subprotocol: null, serverInfo: null, channels: [], messages: 0, first: null, errors: [] };

function finish(code) {
  console.log(JSON.stringify(result));
  process.exit(code);
}

setTimeout(() => finish(result.messages >= want ? 0 : 1), deadlineS * 1000);

function attempt() {
  const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  const client = new FoxgloveClient({ ws });
  let opened = false;
  client.on("open", () => { opened = true; result.subprotocol = ws.protocol; });
  client.on("error", (e) => { if (opened) result.errors.push(String(e && e.message || e)); });
  client.on("close", () => {
    if (!opened && Date.now() < deadline) setTimeout(attempt, 200);
    else finish(result.messages >= want ? 0 : 1);
  });
  client.on("serverInfo", (info) => { result.serverInfo = info.name; });
  client.on("advertise", (channels) => {
    for (const c of channels) {
      result.channels.push(c.topic);
      if (c.topic === topic) client.subscribe(c.id);
    }
  });
  client.on("message", (m) => {
    result.messages += 1;
    if (result.first === null) result.first = JSON.parse(Buffer.from(m.data.buffer, m.data.byteOffset, m.data.byteLength).toString());
    if (result.messages >= want) { client.close(); finish(0); }
  });
}
attempt();
