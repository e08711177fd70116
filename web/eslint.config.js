// ESLint for the console's browser modules (flat config): the recommended rules, browser globals,
// and the one layering rule: a view imports no other view (shared code lives in js/).
import js from "@eslint/js";
import globals from "globals";

export default [
  js.configs.recommended,
  {
    files: ["**/*.js"],
    languageOptions: {ecmaVersion: "latest", sourceType: "module", globals: globals.browser},
  },
  {
    files: ["public/js/views/*.js"],
    rules: {
      "no-restricted-imports": ["error", {patterns: [{regex: "^\\./",
        message: "a view imports no other view: move shared code to js/ (widgets.js, states.js)"}]}],
    },
  },
];
