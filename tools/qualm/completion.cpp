// `qualm completion bash`: a bash completion script made from the CLI11 definitions of
// every verb, so it cannot fall behind the flags:
//
//   source <(qualm completion bash)                     # this shell
//   qualm completion bash > /etc/bash_completion.d/qualm  # every shell
//
// It completes verbs, their subcommands and their flags; a flag's value falls back to
// file names (most values are files or ids that only the user knows).
#include "tools/qualm/verbs.hpp"

#include <cstdio>
#include <string>

namespace qualm::tools {
namespace {

// The flags and subcommands of `app`, space-separated.
std::string words_of(const CLI::App& app) {
  std::string words;
  for (const CLI::App* sub : app.get_subcommands([](const CLI::App*) { return true; }))
    words += sub->get_name() + " ";
  for (const CLI::Option* option : app.get_options()) {
    for (const auto& name : option->get_lnames()) words += "--" + name + " ";
    for (const auto& name : option->get_snames()) words += "-" + name + " ";
  }
  if (!words.empty()) words.pop_back();
  return words;
}

// One `case` arm per command path ("qualm", "qualm query", "qualm query episodes").
void arms(const CLI::App& app, const std::string& path, std::string& out) {
  out += "    \"" + path + "\") words=\"" + words_of(app) + "\" ;;\n";
  for (const CLI::App* sub : app.get_subcommands([](const CLI::App*) { return true; }))
    arms(*sub, path + " " + sub->get_name(), out);
}

std::string bash_script(const CLI::App& root) {
  std::string out =
      "# bash completion for qualm, made by `qualm completion bash`\n"
      "_qualm() {\n"
      "  local cur=\"${COMP_WORDS[COMP_CWORD]}\" path=qualm words i w\n"
      "  # The command path: the words before the cursor that are verbs or subcommands.\n"
      "  for ((i = 1; i < COMP_CWORD; i++)); do\n"
      "    w=\"${COMP_WORDS[i]}\"\n"
      "    case \"$w\" in -*) continue ;; esac\n"
      "    case \" $(_qualm_words \"$path\") \" in *\" $w \"*) path=\"$path $w\" ;; esac\n"
      "  done\n"
      "  words=\"$(_qualm_words \"$path\")\"\n"
      "  if [[ \"$cur\" == -* || -n \"$words\" && \"${COMP_WORDS[COMP_CWORD-1]}\" != -* ]]; then\n"
      "    COMPREPLY=($(compgen -W \"$words\" -- \"$cur\"))\n"
      "  fi\n"
      "  [[ ${#COMPREPLY[@]} -eq 0 ]] && COMPREPLY=($(compgen -f -- \"$cur\"))\n"
      "  return 0\n"
      "}\n"
      "_qualm_words() {\n"
      "  local words=\n"
      "  case \"$1\" in\n";
  arms(root, "qualm", out);
  out +=
      "  esac\n"
      "  echo \"$words\"\n"
      "}\n"
      "complete -o filenames -F _qualm qualm\n";
  return out;
}

void add_completion(CLI::App& verb) {
  auto shell = std::make_shared<std::string>();
  verb.add_option("shell", *shell, "bash (the only one so far)")
      ->required()
      ->check(CLI::IsMember({"bash"}));
  verb.callback([shell, &verb] {
    const CLI::App* root = &verb;
    while (root->get_parent()) root = root->get_parent();
    std::fputs(bash_script(*root).c_str(), stdout);
  });
}

VerbRegistrar registrar{"completion",
                        "Print a shell completion script: source <(qualm completion bash)",
                        add_completion};

}  // namespace
}  // namespace qualm::tools
