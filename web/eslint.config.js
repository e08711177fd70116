// ESLint for the console's browser modules (flat config): the recommended rules, browser globals.
import js from "@eslint/js";
import globals from "globals";

export default [
  js.configs.recommended,
  {
    files: ["**/*.js"],
    languageOptions: {ecmaVersion: "latest", sourceType: "module", globals: globals.browser},
  },
];
