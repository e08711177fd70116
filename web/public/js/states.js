// Run and bench states as the server names them (app/storage/models.py RunState, the bench
// status of app/api/schemas.py).

export const RUN_STATES = ["queued", "conditioning", "running", "completed", "aborted", "failed", "interrupted"];

/** A run in one of these has ended: its state no longer changes. */
export const FINAL_STATES = ["completed", "aborted", "failed", "interrupted"];

export const BENCH_STATES = ["idle", "running", "estopped", "offline", "virtual"];

/** States that can change: shown as unknown while the server is unreachable. */
export const CHANGING_STATES = [...new Set([
  ...RUN_STATES.filter((state) => !isFinal(state)), ...BENCH_STATES])];

export function isFinal(state) {
  return FINAL_STATES.includes(state);
}
