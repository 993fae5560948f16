// The job's live events, GET {API}/jobs/{id}/events (server-sent events: state,
// progress, log, then one "end" at the job's end), read with fetch(), which, unlike
// EventSource, can send the Authorization header: no ticket is needed here.

import { API, getToken } from "./common.js";

function parseFrame(frame) {
  let kind = "message";
  let data = "";
  let id = null;
  for (const line of frame.split("\n")) {
    if (line.startsWith("event:")) kind = line.slice(6).trim();
    else if (line.startsWith("data:")) data += line.slice(5).trim();
    else if (line.startsWith("id:")) id = Number(line.slice(3).trim()) || null;
  }
  return { kind, id, event: data ? JSON.parse(data) : null };
}

/**
 * Reads the stream from after event `after` until it ends, is aborted through the
 * returned controller, or breaks. onEvent(kind, event) is awaited for each event;
 * onOpen() when connected; onClose(error | null) when it ended (not when aborted).
 */
export function followEvents(jobId, after, { onOpen, onEvent, onClose }) {
  const controller = new AbortController();
  (async () => {
    let lastId = after;
    try {
      const response = await fetch(`${API}/jobs/${jobId}/events?after=${after}`, {
        headers: { Authorization: `Bearer ${getToken()}`, Accept: "text/event-stream" },
        signal: controller.signal,
      });
      if (!response.ok) throw new Error(`${response.status} ${response.statusText}`);
      onOpen();
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        let cut;
        while ((cut = buffer.indexOf("\n\n")) >= 0) {
          const { kind, id, event } = parseFrame(buffer.slice(0, cut));
          buffer = buffer.slice(cut + 2);
          if (id !== null) lastId = id;
          if (event) await onEvent(kind, event, lastId);
        }
      }
    } catch (error) {
      if (!controller.signal.aborted) onClose(error, lastId);
      return;
    }
    if (!controller.signal.aborted) onClose(null, lastId);
  })();
  return controller;
}
