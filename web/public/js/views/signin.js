// Sign-in: the OAuth2 password form of POST /api/auth/token.

import {ApiError, signIn} from "../api.js";
import {h, hashQuery} from "../dom.js";

export function render(main) {
  const message = h("p", {class: "error", id: "signin-error", role: "alert"});
  const username = h("input", {id: "username", name: "username", autocomplete: "username",
                               required: true});
  const password = h("input", {id: "password", name: "password", type: "password",
                               autocomplete: "current-password", required: true});
  const button = h("button", {type: "submit", class: "primary"}, "Sign in");
  const form = h("form", {class: "panel signin", onsubmit: submit},
    h("h1", {}, "Sign in"),
    h("p", {class: "muted"}, "trackbench test management console"),
    h("label", {for: "username"}, "User"), username,
    h("label", {for: "password"}, "Password"), password,
    h("p", {}, button), message);
  main.append(form);
  username.focus();

  async function submit(event) {
    event.preventDefault();
    button.disabled = true;
    message.textContent = "";
    try {
      await signIn(username.value.trim(), password.value);
      const next = hashQuery().get("next");
      location.replace(next && !next.startsWith("#/signin") ? next : "#/benches");
    } catch (error) {
      message.textContent = error instanceof ApiError && error.status === 401
        ? "Incorrect user name or password."
        : `Could not sign in: ${error.message}`;
    } finally {
      button.disabled = false;
    }
  }
}
