// Watches a twinsync live view with the reference Foxglove client, @foxglove/ws-protocol's FoxgloveClient (it
// offers "foxglove.websocket.v1"), over the `ws` WebSocket: subscribes to every channel advertised, prints
// "subscribed N" once it has, and at the close one JSON line: the subprotocol, server name, channels, each
// topic's messages (decoded JSON, in order) and the close code and reason.
// Usage: node watch_live.mjs ws://HOST:PORT
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol; // (a CommonJS package)

const url = process.argv[2];
if (!url) {
  console.error("usage: node watch_live.mjs ws://HOST:PORT");
  process.exit(2);
}
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const topicOf = new Map(); // subscription id -> topic
const out = { subprotocol: null, server: null, channels: [], messages: {}, statuses: [] };
const decoder = new TextDecoder();

client.on("open", () => { out.subprotocol = ws.protocol; });
client.on("serverInfo", (info) => { out.server = info.name; });
client.on("status", (s) => { out.statuses.push(s.message); });
client.on("advertise", (channels) => {
  for (const ch of channels) {
    out.channels.push({ topic: ch.topic, encoding: ch.encoding, schemaEncoding: ch.schemaEncoding });
    topicOf.set(client.subscribe(ch.id), ch.topic);
    out.messages[ch.topic] = [];
  }
  console.log(`subscribed ${topicOf.size}`);
});
client.on("message", ({ subscriptionId, data }) => {
  out.messages[topicOf.get(subscriptionId)].push(JSON.parse(decoder.decode(data)));
});
client.on("error", (err) => { console.error(`error: ${err.message ?? err}`); });
client.on("close", (event) => {
  out.close = { code: event.code, reason: event.reason };
  console.log(JSON.stringify(out));
  process.exit(0);
});
